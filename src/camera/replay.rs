//! Replays a recording: at its recorded rate or as fast as it reads,
//! once or looping (sequence numbers and timestamps keep increasing).

use std::path::Path;

use super::{Pacer, Rate, Source, SourceError};
use crate::annotation::Annotation;
use crate::frame::{Frame, Intrinsics};
use crate::recording::{Recording, RecordingError};

pub struct ReplaySource {
    recording: Recording,
    looping: bool,
    pacer: Pacer,
    index: u32,
    loops: u64,
}

/// How fast to replay.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ReplayRate {
    /// At the rate in `recording.json`.
    Recorded,
    /// As fast as frames can be read.
    Unlimited,
}

impl ReplaySource {
    pub fn open(
        dir: &Path,
        rate: ReplayRate,
        looping: bool,
    ) -> Result<ReplaySource, RecordingError> {
        let recording = Recording::open(dir)?;
        let rate = match rate {
            ReplayRate::Recorded => Rate::Fps(recording.info.frame_rate),
            ReplayRate::Unlimited => Rate::Unlimited,
        };
        Ok(ReplaySource {
            recording,
            looping,
            pacer: Pacer::new(rate),
            index: 0,
            loops: 0,
        })
    }

    pub fn recording(&self) -> &Recording {
        &self.recording
    }
}

impl Source for ReplaySource {
    fn describe(&self) -> String {
        format!("replay:{}", self.recording.dir().display())
    }

    fn intrinsics(&self) -> Intrinsics {
        self.recording.info.intrinsics
    }

    fn frame_rate(&self) -> f64 {
        self.recording.info.frame_rate
    }

    fn next_frame(
        &mut self,
        frame: &mut Frame,
        annotation: &mut Annotation,
    ) -> Result<bool, SourceError> {
        if self.index >= self.recording.len() {
            if !self.looping || self.recording.is_empty() {
                return Ok(false);
            }
            self.index = 0;
            self.loops += 1;
        }
        self.pacer.wait();
        self.recording.read_frame(self.index, frame, annotation)?;
        let n = self.recording.len() as u64;
        let period_us = (n as f64 * 1e6 / self.recording.info.frame_rate).round() as u64;
        frame.sequence += self.loops * n;
        frame.timestamp_us += self.loops * period_us;
        self.index += 1;
        Ok(true)
    }
}
