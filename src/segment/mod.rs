//! Segmentation: a frame in, instance masks with category and score out.
//!
//! [`Segmenter`] is the seam a user plugs their own detector into: it
//! fills a caller's [`Segmentation`] (one mask of instance values, one
//! [`Instance`] per value) so that nothing is allocated per frame.
//! [`RecordedMasks`] is the implementation for sources that carry ground
//! truth (recordings, the simulator): their masks and categories, score 1.
//! [`tabletop`] finds the objects standing on a support plane from the
//! depth image alone, for cameras.

pub mod tabletop;

use crate::annotation::{Annotation, BACKGROUND};
use crate::frame::Frame;
use crate::pose::Category;

/// One segmented object.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Instance {
    /// Its value in [`Segmentation::mask`] (never [`BACKGROUND`]).
    pub id: u8,
    pub category: Category,
    /// Confidence, 0 to 1.
    pub score: f32,
    /// For mugs, whether the handle is visible, where known (decides the
    /// symmetric flag; unknown counts as visible).
    pub handle_visible: Option<bool>,
}

/// A frame's instances: a mask of the frame's size holding each pixel's
/// instance value ([`BACKGROUND`] where none), and the instances.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Segmentation {
    pub mask: Vec<u8>,
    pub instances: Vec<Instance>,
}

impl Segmentation {
    pub fn clear(&mut self) {
        self.mask.clear();
        self.instances.clear();
    }
}

/// Why a frame could not be segmented.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SegmentError {
    /// The segmenter needs ground truth the frame does not carry.
    #[error(
        "{segmenter}: frame {frame} has no recorded masks (a camera source needs a live segmenter)"
    )]
    NoMasks { segmenter: String, frame: u64 },
    /// The tabletop segmenter found no support plane.
    #[error("{segmenter}: {why}")]
    NoTable { segmenter: String, why: String },
    /// The classifier failed on a frame's regions.
    #[error("{segmenter}: frame {frame}: the classifier failed: {why}")]
    Classifier {
        segmenter: String,
        frame: u64,
        why: String,
    },
    /// A mask of the wrong size.
    #[error("{segmenter}: frame {frame}: a mask of {len} values for {pixels} pixels")]
    MaskSize {
        segmenter: String,
        frame: u64,
        len: usize,
        pixels: usize,
    },
}

/// Finds the objects of a frame.
pub trait Segmenter: Send {
    /// What this segmenter is, for messages.
    fn describe(&self) -> String;

    /// Segments `frame` into `out` (cleared first). `truth` is the frame's
    /// ground truth where the source has it, else empty.
    fn segment(
        &mut self,
        frame: &Frame,
        truth: &Annotation,
        out: &mut Segmentation,
    ) -> Result<(), SegmentError>;
}

/// The recorded (or simulated) masks and categories: every labelled
/// instance with a category, score 1; distractors are left out.
#[derive(Clone, Copy, Debug, Default)]
pub struct RecordedMasks;

impl Segmenter for RecordedMasks {
    fn describe(&self) -> String {
        "recorded masks".into()
    }

    fn segment(
        &mut self,
        frame: &Frame,
        truth: &Annotation,
        out: &mut Segmentation,
    ) -> Result<(), SegmentError> {
        out.clear();
        if !truth.is_known() {
            return Err(SegmentError::NoMasks {
                segmenter: self.describe(),
                frame: frame.sequence,
            });
        }
        let pixels = frame.intrinsics.pixel_count();
        if truth.mask.len() != pixels {
            return Err(SegmentError::MaskSize {
                segmenter: self.describe(),
                frame: frame.sequence,
                len: truth.mask.len(),
                pixels,
            });
        }
        out.mask.extend_from_slice(&truth.mask);
        out.instances
            .extend(truth.instances.iter().filter_map(|label| {
                Some(Instance {
                    id: label.id,
                    category: label.category?,
                    score: 1.0,
                    handle_visible: label.handle_visible,
                })
                .filter(|i| i.id != BACKGROUND)
            }));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::annotation::InstanceLabel;
    use crate::frame::Intrinsics;

    #[test]
    fn recorded_masks_give_the_categorised_instances() {
        let frame = Frame::new(Intrinsics::REAL275);
        let mut truth = Annotation {
            mask: vec![BACKGROUND; frame.intrinsics.pixel_count()],
            ..Annotation::default()
        };
        truth.instances = vec![
            InstanceLabel::for_test(1, Some(Category::Mug), [0; 4]),
            InstanceLabel::for_test(2, None, [0; 4]),
        ];
        let mut out = Segmentation::default();
        RecordedMasks
            .segment(&frame, &truth, &mut out)
            .expect("masks");
        assert_eq!(out.instances.len(), 1);
        assert_eq!(
            (out.instances[0].id, out.instances[0].category),
            (1, Category::Mug)
        );
        assert_eq!(out.mask.len(), truth.mask.len());
    }

    #[test]
    fn frames_without_masks_or_with_wrong_sizes_are_errors() {
        let frame = Frame::new(Intrinsics::REAL275);
        let mut out = Segmentation::default();
        let e = RecordedMasks
            .segment(&frame, &Annotation::default(), &mut out)
            .expect_err("no truth");
        assert!(e.to_string().contains("no recorded masks"), "{e}");
        let truth = Annotation {
            mask: vec![BACKGROUND; 10],
            ..Annotation::default()
        };
        let e = RecordedMasks
            .segment(&frame, &truth, &mut out)
            .expect_err("size");
        assert!(e.to_string().contains("10 values"), "{e}");
    }
}
