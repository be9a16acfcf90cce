//! The REAL275 evaluation protocol (docs/EVALUATION.md): 3D IoU and pose
//! errors with the symmetry rules, greedy score-ordered matching per class
//! and image, VOC all-point AP per class over the published threshold grids,
//! the mean over the six classes; report tables, JSON curves and plots.
//!
//! The published numpy computation is followed step by step (sort orders,
//! tie breaks, float32 IoU and recall, strict and non-strict comparisons,
//! pairwise summation), so that the same inputs give the same AP. Where
//! that computation is wrong, [`IouMode`] offers the corrected and the exact
//! IoU beside it.
//!
//! Layers: [`iou`] and [`clip`] (box overlap), [`ap`] (average precision),
//! this module (matching and the AP grids), [`input`] (results files and
//! ground truth from recordings), [`report`] (Markdown, JSON) and [`plot`]
//! (PNG curves). [`masks`] scores a segmenter's instance masks.

pub mod ap;
pub mod clip;
pub mod input;
pub mod iou;
pub mod masks;
#[cfg(feature = "plots")]
pub mod plot;
pub mod report;

pub use iou::IouMode;

use crate::math::{Mat3, Vec3};
use crate::pose::{Category, Pose};

/// A box as the published evaluation describes it: `sRT` (a similarity
/// whose linear part is `s·R`, translation in metres) applied to an
/// axis-aligned box of extents `extent` centred at the origin. A [`Pose`]
/// is the case `s = 1`, `extent = size`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoxPose {
    /// `s·R`, canonical → camera.
    pub linear: Mat3,
    /// Box centre in the camera frame, metres.
    pub translation: Vec3,
    /// Box extents before `linear` (metres when `s = 1`).
    pub extent: Vec3,
}

impl BoxPose {
    pub fn from_pose(p: &Pose) -> BoxPose {
        BoxPose {
            linear: p.rotation,
            translation: p.translation,
            extent: p.size,
        }
    }

    /// The 8 corners in the camera frame, in the published order
    /// (x, y, z signs): (+,+,+) (+,+,−) (−,+,+) (−,+,−) (+,−,+) (+,−,−)
    /// (−,−,+) (−,−,−).
    pub fn corners(&self) -> [Vec3; 8] {
        let h = self.extent * 0.5;
        let mut out = [Vec3::ZERO; 8];
        for (i, c) in out.iter_mut().enumerate() {
            let sz = if i & 1 == 0 { 1.0 } else { -1.0 };
            let sx = if i & 2 == 0 { 1.0 } else { -1.0 };
            let sy = if i & 4 == 0 { 1.0 } else { -1.0 };
            *c = self.linear * Vec3::new(sx * h.x, sy * h.y, sz * h.z) + self.translation;
        }
        out
    }

    /// The rotation: `linear / ∛det(linear)`.
    pub fn rotation(&self) -> Mat3 {
        let s = libm::cbrt(self.linear.det());
        let mut r = self.linear;
        for row in &mut r.m {
            for v in row {
                *v /= s;
            }
        }
        r
    }
}

/// One ground-truth object.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GroundTruth {
    pub category: Category,
    pub placement: BoxPose,
    /// Symmetric about y for the evaluation: bottle, bowl, can, and a mug
    /// whose handle is not visible.
    pub symmetric: bool,
}

/// One prediction. `placement` is `None` for a prediction whose pose had a
/// non-finite number: it stays in the ranking with its score and never
/// matches (a counted miss).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prediction {
    pub category: Category,
    pub score: f64,
    pub placement: Option<BoxPose>,
}

/// One image's ground truth and predictions.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Image {
    pub id: String,
    pub ground_truth: Vec<GroundTruth>,
    pub predictions: Vec<Prediction>,
}

/// Threshold grids. [`Grids::published`] is what the paper's table uses.
#[derive(Clone, Debug, PartialEq)]
pub struct Grids {
    /// 3D IoU thresholds (fractions).
    pub iou: Vec<f64>,
    /// Rotation thresholds, degrees; the published grid ends with 360, which
    /// ignores rotation.
    pub degrees: Vec<f64>,
    /// Translation thresholds, centimetres; the published grid ends with
    /// 100, which ignores translation.
    pub centimetres: Vec<f64>,
    /// The IoU threshold whose matches the pose metrics are computed on.
    pub pose_iou: f64,
}

impl Grids {
    /// IoU 0.00..=1.00 step 0.01; rotation 0..=60° step 1 and 360;
    /// translation 0..=10 cm step 0.5 and 100; poses among pairs matched at
    /// IoU 0.1. Values computed as the published Python computes them
    /// (`i / 100`, `i / 2`).
    pub fn published() -> Grids {
        let mut degrees: Vec<f64> = (0..=60).map(f64::from).collect();
        degrees.push(360.0);
        let mut centimetres: Vec<f64> = (0..=20).map(|i| i as f64 / 2.0).collect();
        centimetres.push(100.0);
        Grids {
            iou: (0..=100).map(|i| i as f64 / 100.0).collect(),
            degrees,
            centimetres,
            pose_iou: 0.1,
        }
    }

    /// Index of `value` in `grid`, compared exactly.
    pub fn index(grid: &[f64], value: f64) -> Option<usize> {
        grid.iter().position(|&g| g == value)
    }
}

/// AP curves of one class (or of the mean).
#[derive(Clone, Debug, PartialEq)]
pub struct Curves {
    /// AP per IoU threshold; `None` for a class without ground truth.
    pub iou: Option<Vec<f64>>,
    /// AP per (rotation, translation) threshold pair, rotation-major;
    /// `None` for a class without ground truth.
    pub pose: Option<Vec<f64>>,
}

/// Counts and curves of one class.
#[derive(Clone, Debug, PartialEq)]
pub struct ClassResult {
    pub category: Category,
    pub ground_truth: usize,
    pub predictions: usize,
    /// Ground truth matched at the pose IoU threshold: the recall
    /// denominator of the pose metrics, as published.
    pub pose_ground_truth: usize,
    pub curves: Curves,
}

/// The result of an evaluation.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluation {
    pub mode: IouMode,
    pub grids: Grids,
    pub images: usize,
    /// Predictions with a non-finite pose (misses).
    pub non_finite_predictions: usize,
    pub classes: Vec<ClassResult>,
    /// Mean over the classes that have ground truth (all six in REAL275,
    /// where this equals the published mean).
    pub mean: Curves,
}

impl Evaluation {
    /// AP of `curves` at IoU threshold `iou`.
    pub fn iou_ap(&self, curves: &Curves, iou: f64) -> Option<f64> {
        let i = Grids::index(&self.grids.iou, iou)?;
        curves.iou.as_ref().map(|c| c[i])
    }

    /// AP of `curves` at (`degrees`, `centimetres`).
    pub fn pose_ap(&self, curves: &Curves, degrees: f64, centimetres: f64) -> Option<f64> {
        let d = Grids::index(&self.grids.degrees, degrees)?;
        let c = Grids::index(&self.grids.centimetres, centimetres)?;
        curves
            .pose
            .as_ref()
            .map(|p| p[d * self.grids.centimetres.len() + c])
    }
}

/// Rotation error in degrees and translation error in centimetres of
/// `pred` against `gt`, published formulas: rotations from `sRT / ∛det`;
/// for a symmetric object the angle between the two y axes, otherwise
/// `acos((tr(R₁R₂ᵀ) − 1)/2)`, the cosine clipped to [−1, 1].
pub fn pose_errors(pred: &BoxPose, gt: &BoxPose, symmetric: bool) -> (f64, f64) {
    let r1 = pred.rotation();
    let r2 = gt.rotation();
    let cos = if symmetric {
        let (y1, y2) = (r1.col(1), r2.col(1));
        y1.dot(y2) / (y1.norm() * y2.norm())
    } else {
        let r = r1 * r2.transpose();
        (r.m[0][0] + r.m[1][1] + r.m[2][2] - 1.0) / 2.0
    };
    let theta = libm::acos(cos.clamp(-1.0, 1.0)) * 180.0 / core::f64::consts::PI;
    let shift = (pred.translation - gt.translation).norm() * 100.0;
    (theta, shift)
}

/// Per-class match records gathered over all images.
#[derive(Default)]
struct ClassAccumulator {
    ground_truth: usize,
    /// Scores of the class's predictions, image by image, each image's in
    /// its score order.
    iou_scores: Vec<f64>,
    /// Per image, threshold-major: `[t * n + k]` says whether the image's
    /// k-th prediction of the class matched at IoU threshold t.
    iou_matched_by_image: Vec<Vec<bool>>,
    pose_ground_truth: usize,
    pose_scores: Vec<f64>,
    /// As `iou_matched_by_image`, per (rotation, translation) threshold.
    pose_matched_by_image: Vec<Vec<bool>>,
}

/// Runs the protocol on `images` with `mode` over `grids`.
pub fn evaluate(images: &[Image], mode: IouMode, grids: &Grids) -> Evaluation {
    let pose_t = Grids::index(&grids.iou, grids.pose_iou);
    let n_iou = grids.iou.len();
    let n_pose = grids.degrees.len() * grids.centimetres.len();
    let mut acc: Vec<ClassAccumulator> = Category::ALL
        .iter()
        .map(|_| ClassAccumulator::default())
        .collect();
    let mut non_finite = 0;
    let mut scratch = MatchScratch::default();
    for image in images {
        non_finite += image
            .predictions
            .iter()
            .filter(|p| p.placement.is_none())
            .count();
        for cat in Category::ALL {
            let a = &mut acc[cat.index()];
            scratch.gather(image, cat);
            a.ground_truth += scratch.gt.len();
            scratch.match_iou(mode, grids);
            for &k in &scratch.pred {
                a.iou_scores.push(image.predictions[k].score);
            }
            a.iou_matched_by_image
                .push(scratch.iou_pred_match.iter().map(Option::is_some).collect());

            // Poses among the pairs matched at the pose IoU threshold.
            let Some(pt) = pose_t else { continue };
            scratch.select_pose_pairs(pt);
            a.pose_ground_truth += scratch.pose_gt.len();
            scratch.match_poses(image, grids);
            for &k in &scratch.pose_pred {
                a.pose_scores.push(image.predictions[k].score);
            }
            a.pose_matched_by_image
                .push(scratch.pose_pred_match.clone());
        }
    }

    let mut terms = Vec::new();
    let classes: Vec<ClassResult> = Category::ALL
        .iter()
        .map(|&cat| {
            let a = &acc[cat.index()];
            let curves = if a.ground_truth == 0 {
                Curves {
                    iou: None,
                    pose: None,
                }
            } else {
                Curves {
                    iou: Some(ap_grid(
                        &a.iou_scores,
                        &a.iou_matched_by_image,
                        n_iou,
                        a.ground_truth,
                        &mut terms,
                    )),
                    pose: Some(ap_grid(
                        &a.pose_scores,
                        &a.pose_matched_by_image,
                        n_pose,
                        a.pose_ground_truth,
                        &mut terms,
                    )),
                }
            };
            ClassResult {
                category: cat,
                ground_truth: a.ground_truth,
                predictions: a.iou_scores.len(),
                pose_ground_truth: a.pose_ground_truth,
                curves,
            }
        })
        .collect();
    let mean = Curves {
        iou: mean_curve(classes.iter().filter_map(|c| c.curves.iou.as_deref())),
        pose: mean_curve(classes.iter().filter_map(|c| c.curves.pose.as_deref())),
    };
    Evaluation {
        mode,
        grids: grids.clone(),
        images: images.len(),
        non_finite_predictions: non_finite,
        classes,
        mean,
    }
}

/// Element-wise mean, summed left to right as numpy's mean over the class
/// axis does.
fn mean_curve<'a>(curves: impl Iterator<Item = &'a [f64]> + Clone) -> Option<Vec<f64>> {
    let count = curves.clone().count();
    let len = curves.clone().next()?.len();
    let mut sum = vec![0.0; len];
    for c in curves {
        for (s, v) in sum.iter_mut().zip(c) {
            *s += v;
        }
    }
    Some(sum.into_iter().map(|s| s / count as f64).collect())
}

/// AP for every threshold of one class: all predictions ranked once by
/// score (descending; ties: the later one first, as numpy's reversed
/// argsort of a stable sort), then one AP per threshold.
fn ap_grid(
    scores: &[f64],
    matched_by_image: &[Vec<bool>],
    thresholds: usize,
    n_gt: usize,
    terms: &mut Vec<f64>,
) -> Vec<f64> {
    let n = scores.len();
    // Position of each prediction in its image's flag block.
    let mut location = Vec::with_capacity(n);
    for (img, flags) in matched_by_image.iter().enumerate() {
        let np = flags.len() / thresholds.max(1);
        for k in 0..np {
            location.push((img, np, k));
        }
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(b.cmp(&a)));
    let mut ranked = vec![false; n];
    (0..thresholds)
        .map(|t| {
            for (r, &i) in order.iter().enumerate() {
                let (img, np, k) = location[i];
                ranked[r] = matched_by_image[img][t * np + k];
            }
            ap::average_precision(&ranked, n_gt, terms)
        })
        .collect()
}

/// Reused per-image, per-class working memory of the matching.
#[derive(Default)]
struct MatchScratch {
    /// Indices into the image's ground truth, in input order.
    gt: Vec<usize>,
    /// Indices into the image's predictions, in score order.
    pred: Vec<usize>,
    gt_placements: Vec<(BoxPose, bool)>,
    pred_placements: Vec<Option<BoxPose>>,
    /// IoU as float32, `[pred][gt]`, NaN for a non-finite prediction.
    overlaps: Vec<f32>,
    /// Per prediction, its ground-truth candidates in IoU order.
    candidates: Vec<usize>,
    /// `[threshold][pred]` → matched ground truth (position in `gt`).
    iou_pred_match: Vec<Option<usize>>,
    iou_gt_matched: Vec<bool>,
    /// Positions (in `pred` / `gt`) of the pairs matched at the pose IoU.
    pose_pred: Vec<usize>,
    pose_gt: Vec<usize>,
    /// `[pred][gt]` (rotation°, translation cm).
    errors: Vec<(f64, f64)>,
    pose_order: Vec<usize>,
    /// `[rotation][translation][pred]` → matched.
    pose_pred_match: Vec<bool>,
    pose_gt_matched: Vec<bool>,
}

impl MatchScratch {
    /// The class's ground truth (input order) and predictions (score
    /// descending; ties: the later one first).
    fn gather(&mut self, image: &Image, cat: Category) {
        self.gt.clear();
        self.gt.extend(
            image
                .ground_truth
                .iter()
                .enumerate()
                .filter(|(_, g)| g.category == cat)
                .map(|(i, _)| i),
        );
        self.pred.clear();
        self.pred.extend(
            image
                .predictions
                .iter()
                .enumerate()
                .filter(|(_, p)| p.category == cat)
                .map(|(i, _)| i),
        );
        let preds = &image.predictions;
        self.pred
            .sort_by(|&a, &b| preds[b].score.total_cmp(&preds[a].score).then(b.cmp(&a)));
        self.gt_placements.clear();
        self.gt_placements.extend(self.gt.iter().map(|&i| {
            (
                image.ground_truth[i].placement,
                image.ground_truth[i].symmetric,
            )
        }));
        self.pred_placements.clear();
        self.pred_placements
            .extend(self.pred.iter().map(|&i| preds[i].placement));
    }

    /// Published IoU matching, for every IoU threshold: each prediction in
    /// score order takes the unmatched ground truth of highest IoU; the
    /// search stops at the first IoU below the threshold, and a match needs
    /// IoU strictly above it.
    fn match_iou(&mut self, mode: IouMode, grids: &Grids) {
        let (np, ng) = (self.pred.len(), self.gt.len());
        self.overlaps.clear();
        for p in &self.pred_placements {
            for (g, symmetric) in &self.gt_placements {
                self.overlaps.push(match p {
                    Some(p) => iou::iou(mode, p, g, *symmetric) as f32,
                    None => f32::NAN,
                });
            }
        }
        // Candidate order per prediction: IoU descending, ties the later
        // ground truth first; NaN first (numpy sorts NaN last, then the
        // order is reversed), where it never matches.
        self.candidates.clear();
        for i in 0..np {
            let row = &self.overlaps[i * ng..(i + 1) * ng];
            let start = self.candidates.len();
            self.candidates.extend(0..ng);
            self.candidates[start..].sort_by(|&a, &b| {
                let key = |v: f32| if v.is_nan() { f32::INFINITY } else { v };
                key(row[b]).total_cmp(&key(row[a])).then(b.cmp(&a))
            });
        }
        self.iou_pred_match.clear();
        self.iou_pred_match.resize(grids.iou.len() * np, None);
        for (t, &thres) in grids.iou.iter().enumerate() {
            self.iou_gt_matched.clear();
            self.iou_gt_matched.resize(ng, false);
            for i in 0..np {
                for &j in &self.candidates[i * ng..(i + 1) * ng] {
                    if self.iou_gt_matched[j] {
                        continue;
                    }
                    // The published comparison: float32 IoU against the
                    // float64 threshold.
                    let v = self.overlaps[i * ng + j] as f64;
                    if v < thres {
                        break;
                    }
                    if v > thres {
                        self.iou_gt_matched[j] = true;
                        self.iou_pred_match[t * np + i] = Some(j);
                        break;
                    }
                }
            }
        }
    }

    /// The predictions and ground truth matched at IoU threshold index `t`
    /// (predictions in score order, ground truth in input order).
    fn select_pose_pairs(&mut self, t: usize) {
        let np = self.pred.len();
        let row = &self.iou_pred_match[t * np..(t + 1) * np];
        self.pose_pred.clear();
        self.pose_pred.extend((0..np).filter(|&i| row[i].is_some()));
        self.pose_gt.clear();
        self.pose_gt
            .extend((0..self.gt.len()).filter(|j| row.contains(&Some(*j))));
        // Back to image indices for the scores.
        for k in &mut self.pose_pred {
            *k = self.pred[*k];
        }
    }

    /// Published pose matching for every (rotation, translation) threshold:
    /// each prediction takes the first unmatched ground truth, in order of
    /// rotation error + translation error, whose errors are both within.
    fn match_poses(&mut self, image: &Image, grids: &Grids) {
        let (np, ng) = (self.pose_pred.len(), self.pose_gt.len());
        self.errors.clear();
        for &k in &self.pose_pred {
            let p = image.predictions[k].placement;
            for &j in &self.pose_gt {
                let (g, symmetric) = self.gt_placements[j];
                // Every prediction here matched at IoU, so it has a pose; an
                // infinite error could never match anyway.
                self.errors.push(match p {
                    Some(p) => pose_errors(&p, &g, symmetric),
                    None => (f64::INFINITY, f64::INFINITY),
                });
            }
        }
        self.pose_order.clear();
        for i in 0..np {
            let row = &self.errors[i * ng..(i + 1) * ng];
            let start = self.pose_order.len();
            self.pose_order.extend(0..ng);
            self.pose_order[start..].sort_by(|&a, &b| {
                (row[a].0 + row[a].1)
                    .total_cmp(&(row[b].0 + row[b].1))
                    .then(a.cmp(&b))
            });
        }
        let n_pairs = grids.degrees.len() * grids.centimetres.len();
        self.pose_pred_match.clear();
        self.pose_pred_match.resize(n_pairs * np, false);
        if np == 0 || ng == 0 {
            return;
        }
        for (d, &deg) in grids.degrees.iter().enumerate() {
            for (s, &cm) in grids.centimetres.iter().enumerate() {
                let pair = d * grids.centimetres.len() + s;
                self.pose_gt_matched.clear();
                self.pose_gt_matched.resize(ng, false);
                for i in 0..np {
                    for &j in &self.pose_order[i * ng..(i + 1) * ng] {
                        let (theta, shift) = self.errors[i * ng + j];
                        if self.pose_gt_matched[j] || theta > deg || shift > cm {
                            continue;
                        }
                        self.pose_gt_matched[j] = true;
                        self.pose_pred_match[pair * np + i] = true;
                        break;
                    }
                }
            }
        }
    }
}
