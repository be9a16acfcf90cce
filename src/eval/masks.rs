//! Instance masks against the ground truth: how a segmenter's regions
//! match a frame's labelled instances by mask IoU, its failures counted
//! (merged objects, objects lost at the image border, distractors taken
//! for a category), and the mask AP at IoU 0.5 per category where regions
//! carry a category and a score.

use crate::annotation::{Annotation, BACKGROUND};
use crate::pose::Category;

use super::ap::average_precision;

/// A region is an instance when their mask IoU reaches this.
pub const MATCH_IOU: f64 = 0.5;
/// A region holding this share of two or more instances' pixels merged them.
pub const MERGED_SHARE: f64 = 0.5;

/// What a region is, judged by the ground truth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RegionTruth {
    /// Mask IoU ≥ [`MATCH_IOU`] with one labelled instance (a distractor
    /// when `category` is `None`).
    Object {
        id: u8,
        category: Option<Category>,
        iou: f64,
    },
    /// Holds most of the pixels of two or more instances.
    Merged,
    /// Anything else: table fragments, the room, a part of an object.
    Other,
}

/// Pixel counts of every (instance, region) pair of one frame.
pub struct Overlap {
    counts: Vec<u32>,
    truth_area: [u32; 256],
    region_area: [u32; 256],
}

impl Default for Overlap {
    fn default() -> Self {
        Overlap {
            counts: vec![0; 256 * 256],
            truth_area: [0; 256],
            region_area: [0; 256],
        }
    }
}

impl Overlap {
    /// Counts the overlaps of two masks of one frame.
    pub fn compute(&mut self, truth: &[u8], regions: &[u8]) {
        self.counts.fill(0);
        self.truth_area = [0; 256];
        self.region_area = [0; 256];
        for (&t, &r) in truth.iter().zip(regions) {
            self.counts[t as usize * 256 + r as usize] += 1;
            self.truth_area[t as usize] += 1;
            self.region_area[r as usize] += 1;
        }
    }

    pub fn iou(&self, truth: u8, region: u8) -> f64 {
        let inter = self.counts[truth as usize * 256 + region as usize] as f64;
        let union =
            (self.truth_area[truth as usize] + self.region_area[region as usize]) as f64 - inter;
        if union > 0.0 {
            inter / union
        } else {
            0.0
        }
    }

    /// What `region` is among `truth`'s instances.
    pub fn judge(&self, region: u8, truth: &Annotation) -> RegionTruth {
        let mut best: Option<(f64, u8, Option<Category>)> = None;
        let mut held = 0;
        for label in &truth.instances {
            let inside = self.counts[label.id as usize * 256 + region as usize] as f64;
            let area = self.truth_area[label.id as usize] as f64;
            if area > 0.0 && inside >= MERGED_SHARE * area {
                held += 1;
            }
            let iou = self.iou(label.id, region);
            if best.is_none_or(|(b, _, _)| iou > b) {
                best = Some((iou, label.id, label.category));
            }
        }
        match best {
            _ if held >= 2 => RegionTruth::Merged,
            Some((iou, id, category)) if iou >= MATCH_IOU => {
                RegionTruth::Object { id, category, iou }
            }
            _ => RegionTruth::Other,
        }
    }
}

/// One category's instances and detections.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CategoryMasks {
    /// Labelled instances with pixels.
    pub instances: usize,
    /// Those a region is ([`RegionTruth::Object`]), whatever its class.
    pub found: usize,
    /// Detections (score, true positive) for the AP.
    detections: Vec<(f32, bool)>,
}

impl CategoryMasks {
    /// Mask AP at IoU 0.5 (VOC all-point), `None` without detections.
    pub fn ap(&self) -> Option<f64> {
        if self.detections.is_empty() || self.instances == 0 {
            return None;
        }
        let mut d = self.detections.clone();
        d.sort_by(|a, b| b.0.total_cmp(&a.0));
        let matched: Vec<bool> = d.iter().map(|x| x.1).collect();
        Some(average_precision(&matched, self.instances, &mut Vec::new()))
    }

    pub fn recall(&self) -> f64 {
        self.found as f64 / self.instances.max(1) as f64
    }
}

/// One region of a frame as the evaluation sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScoredRegion {
    pub id: u8,
    /// The segmenter's category and score, `None` when it gives none (or
    /// calls the region no object).
    pub class: Option<(Category, f32)>,
}

/// The whole evaluation, frame by frame.
#[derive(Default)]
pub struct MaskEvaluation {
    pub frames: usize,
    /// Frames the segmenter could not segment (no table).
    pub failed_frames: usize,
    pub per_category: [CategoryMasks; 6],
    pub regions: usize,
    pub regions_object: usize,
    pub regions_distractor: usize,
    pub regions_merged: usize,
    pub regions_other: usize,
    /// Category instances inside merged regions.
    pub merged_instances: usize,
    /// Category instances no region matches, and those of them whose
    /// ground-truth box touches the image border.
    pub lost: usize,
    pub lost_at_border: usize,
    /// Regions matching a distractor that were given a category.
    pub distractors_as_category: usize,
    /// Regions given a category that matches no instance of it.
    pub false_categories: usize,
    overlap: Overlap,
    matched: Vec<u8>,
    /// Instances a region of this frame is (judged [`RegionTruth::Object`]).
    objects: Vec<u8>,
}

impl MaskEvaluation {
    /// A frame the segmenter failed on: its instances count as lost.
    pub fn add_failed(&mut self, truth: &Annotation, width: u32, height: u32) {
        self.frames += 1;
        self.failed_frames += 1;
        for label in &truth.instances {
            if let Some(c) = label.category.filter(|_| label.visible_pixels > 0) {
                self.per_category[c.index()].instances += 1;
                self.lose(label.bbox, width, height);
            }
        }
    }

    fn lose(&mut self, bbox: [u32; 4], width: u32, height: u32) {
        self.lost += 1;
        if bbox[0] == 0 || bbox[1] == 0 || bbox[2] + 1 >= width || bbox[3] + 1 >= height {
            self.lost_at_border += 1;
        }
    }

    /// Adds a segmented frame: `mask` holds the region ids of `regions`.
    pub fn add(
        &mut self,
        truth: &Annotation,
        mask: &[u8],
        regions: &[ScoredRegion],
        width: u32,
        height: u32,
    ) {
        self.frames += 1;
        self.overlap.compute(&truth.mask, mask);
        self.matched.clear();
        self.objects.clear();
        let mut order: Vec<&ScoredRegion> = regions.iter().collect();
        order.sort_by(|a, b| {
            let s = |r: &ScoredRegion| r.class.map_or(f32::NEG_INFINITY, |c| c.1);
            s(b).total_cmp(&s(a))
        });
        let mut merged_regions = Vec::new();
        for r in order {
            self.regions += 1;
            let judged = self.overlap.judge(r.id, truth);
            match judged {
                RegionTruth::Object { category: None, .. } => {
                    self.regions_distractor += 1;
                    if r.class.is_some() {
                        self.distractors_as_category += 1;
                    }
                }
                RegionTruth::Object { id, .. } => {
                    self.regions_object += 1;
                    self.objects.push(id);
                }
                RegionTruth::Merged => {
                    self.regions_merged += 1;
                    merged_regions.push(r.id);
                }
                RegionTruth::Other => self.regions_other += 1,
            }
            if let Some((category, score)) = r.class {
                let tp = match judged {
                    RegionTruth::Object {
                        id,
                        category: Some(c),
                        ..
                    } if c == category && !self.matched.contains(&id) => {
                        self.matched.push(id);
                        true
                    }
                    _ => false,
                };
                if !tp {
                    self.false_categories += 1;
                }
                self.per_category[category.index()]
                    .detections
                    .push((score, tp));
            }
        }
        for label in &truth.instances {
            let Some(c) = label.category else { continue };
            if label.visible_pixels == 0 || label.id == BACKGROUND {
                continue;
            }
            self.per_category[c.index()].instances += 1;
            let found = self.objects.contains(&label.id);
            if found {
                self.per_category[c.index()].found += 1;
            } else {
                let area = self.overlap.truth_area[label.id as usize] as f64;
                if merged_regions.iter().any(|&r| {
                    self.overlap.counts[label.id as usize * 256 + r as usize] as f64
                        >= MERGED_SHARE * area
                }) {
                    self.merged_instances += 1;
                }
                self.lose(label.bbox, width, height);
            }
        }
    }

    /// Category instances over all categories, and how many were found.
    pub fn totals(&self) -> (usize, usize) {
        self.per_category
            .iter()
            .fold((0, 0), |(n, f), c| (n + c.instances, f + c.found))
    }
}

impl MaskEvaluation {
    /// The per-category table and the failure counts, in Markdown.
    pub fn markdown(&self) -> String {
        let mut out = String::from(
            "| category | instances | found (IoU ≥ 0.5) | recall | mask AP@0.5 |\n|---|---:|---:|---:|---:|\n",
        );
        for c in Category::ALL {
            let m = &self.per_category[c.index()];
            let ap = m.ap().map_or("—".into(), |a| format!("{:.1}", 100.0 * a));
            out += &format!(
                "| {} | {} | {} | {:.1} | {ap} |\n",
                c.name(),
                m.instances,
                m.found,
                100.0 * m.recall()
            );
        }
        let (n, found) = self.totals();
        out += &format!(
            "| all | {n} | {found} | {:.1} | |\n\n",
            100.0 * found as f64 / n.max(1) as f64
        );
        out += &format!(
            "frames: {} ({} without a table)\n\
             regions: {} — {} objects, {} distractors, {} merged, {} other\n\
             lost instances: {} ({} inside merged regions, {} at the image border)\n\
             distractors given a category: {}; regions given a wrong category: {}\n",
            self.frames,
            self.failed_frames,
            self.regions,
            self.regions_object,
            self.regions_distractor,
            self.regions_merged,
            self.regions_other,
            self.lost,
            self.merged_instances,
            self.lost_at_border,
            self.distractors_as_category,
            self.false_categories
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::annotation::InstanceLabel;

    /// A 10x4 frame: instance 1 (mug) in columns 0-2, 2 (bowl) in 3-5,
    /// 3 (a distractor) in 7-9.
    fn truth() -> Annotation {
        let mut mask = vec![BACKGROUND; 40];
        for (i, m) in mask.iter_mut().enumerate() {
            *m = match i % 10 {
                0..=2 => 1,
                3..=5 => 2,
                7..=9 => 3,
                _ => BACKGROUND,
            };
        }
        Annotation {
            mask,
            coord: Vec::new(),
            instances: vec![
                InstanceLabel::for_test(1, Some(Category::Mug), [0, 0, 2, 3]),
                InstanceLabel::for_test(2, Some(Category::Bowl), [3, 0, 5, 3]),
                InstanceLabel::for_test(3, None, [7, 0, 9, 3]),
            ],
        }
    }

    #[test]
    fn regions_are_judged_and_counted_by_hand() {
        let t = truth();
        // Region 1 covers instances 1 and 2 (merged); region 2 is the
        // distractor, classed a can; region 3 is one background pixel.
        let mut mask = vec![BACKGROUND; 40];
        for (i, m) in mask.iter_mut().enumerate() {
            *m = match i % 10 {
                0..=5 => 1,
                7..=9 => 2,
                _ => BACKGROUND,
            };
        }
        mask[6] = 3;
        let regions = [
            ScoredRegion {
                id: 1,
                class: Some((Category::Mug, 0.9)),
            },
            ScoredRegion {
                id: 2,
                class: Some((Category::Can, 0.8)),
            },
            ScoredRegion { id: 3, class: None },
        ];
        let mut e = MaskEvaluation::default();
        e.add(&t, &mask, &regions, 10, 4);
        assert_eq!(
            (e.regions_merged, e.regions_distractor, e.regions_other),
            (1, 1, 1)
        );
        assert_eq!((e.merged_instances, e.lost, e.lost_at_border), (2, 2, 2));
        assert_eq!((e.distractors_as_category, e.false_categories), (1, 2));
        assert_eq!(e.totals(), (2, 0));
        assert_eq!(e.per_category[Category::Mug.index()].ap(), Some(0.0));
    }

    #[test]
    fn matched_regions_give_the_ap_of_their_score_order() {
        let t = truth();
        // Two regions on the mug, the larger (IoU 1) scored lower: the
        // first detection is a false positive (IoU 0.25), the second true.
        let mut mask = vec![BACKGROUND; 40];
        for (i, m) in mask.iter_mut().enumerate() {
            *m = match i % 10 {
                0..=2 if i / 10 > 0 => 1,
                0 => 2,
                3..=5 => 3,
                _ => BACKGROUND,
            };
        }
        let regions = [
            ScoredRegion {
                id: 1,
                class: Some((Category::Mug, 0.5)),
            },
            ScoredRegion {
                id: 2,
                class: Some((Category::Mug, 0.9)),
            },
            ScoredRegion {
                id: 3,
                class: Some((Category::Bowl, 0.7)),
            },
        ];
        let mut e = MaskEvaluation::default();
        e.add(&t, &mask, &regions, 10, 4);
        // Region 1 has 9 of the mug's 12 pixels: IoU 0.75, a match.
        assert_eq!(e.totals(), (2, 2));
        // Mug: precision 0 at rank 1, 1/2 at rank 2 with recall 1: AP 0.5.
        let mug = e.per_category[Category::Mug.index()].ap().expect("ap");
        assert!((mug - 0.5).abs() < 1e-12, "{mug}");
        assert_eq!(e.per_category[Category::Bowl.index()].ap(), Some(1.0));
        let mut failed = MaskEvaluation::default();
        failed.add_failed(&t, 10, 4);
        assert_eq!((failed.failed_frames, failed.lost), (1, 2));
    }
}
