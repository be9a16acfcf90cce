//! Frames held in memory: a recording or the simulator read once, then
//! played without decoding or rendering, round and round if asked. For
//! benchmarks and tests that time or count what comes after the source.

use super::{Source, SourceError};
use crate::annotation::Annotation;
use crate::frame::{Frame, Intrinsics};

/// Frames and their ground truth, played in order `plays` frames long
/// (wrapping around); frame `i` of the play has sequence number `i` and
/// timestamp `i / frame_rate`.
#[derive(Clone, Debug)]
pub struct MemorySource {
    frames: Vec<(Frame, Annotation)>,
    frame_rate: f64,
    next: usize,
    plays: usize,
}

impl MemorySource {
    /// The first `max` frames of `source` (fewer where it ends), played
    /// once.
    pub fn read(source: &mut impl Source, max: usize) -> Result<MemorySource, SourceError> {
        let mut frames = Vec::new();
        while frames.len() < max {
            let mut frame = Frame::new(source.intrinsics());
            let mut annotation = Annotation::default();
            if !source.next_frame(&mut frame, &mut annotation)? {
                break;
            }
            frames.push((frame, annotation));
        }
        Ok(MemorySource::new(frames, source.frame_rate()))
    }

    /// `frames` at `frame_rate`, played once. Panics on no frames.
    pub fn new(frames: Vec<(Frame, Annotation)>, frame_rate: f64) -> MemorySource {
        assert!(!frames.is_empty(), "a memory source needs frames");
        let plays = frames.len();
        MemorySource {
            frames,
            frame_rate,
            next: 0,
            plays,
        }
    }

    /// Plays `plays` frames, wrapping around.
    pub fn playing(mut self, plays: usize) -> MemorySource {
        self.plays = plays;
        self
    }

    pub fn frames(&self) -> &[(Frame, Annotation)] {
        &self.frames
    }
}

impl Source for MemorySource {
    fn describe(&self) -> String {
        format!("{} frames in memory", self.frames.len())
    }

    fn intrinsics(&self) -> Intrinsics {
        self.frames[0].0.intrinsics
    }

    fn frame_rate(&self) -> f64 {
        self.frame_rate
    }

    fn next_frame(
        &mut self,
        frame: &mut Frame,
        annotation: &mut Annotation,
    ) -> Result<bool, SourceError> {
        if self.next >= self.plays {
            return Ok(false);
        }
        let (f, a) = &self.frames[self.next % self.frames.len()];
        frame.clone_from(f);
        annotation.clone_from(a);
        frame.sequence = self.next as u64;
        frame.timestamp_us = (self.next as f64 * 1e6 / self.frame_rate).round() as u64;
        self.next += 1;
        Ok(true)
    }
}
