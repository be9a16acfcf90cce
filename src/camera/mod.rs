//! Frame sources: the [`Source`] trait every camera, recording and the
//! simulator implement, and the pacing that plays them at a frame rate.
//!
//! A source fills a caller's [`Frame`] and [`Annotation`] in place, so a
//! pipeline that reuses them allocates nothing per frame for pixels.

mod replay;
mod sim;

use std::time::{Duration, Instant};

use crate::annotation::Annotation;
use crate::frame::{Frame, Intrinsics};

pub use replay::{ReplayRate, ReplaySource};
pub use sim::SimSource;

/// Why a source could not deliver a frame.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("recording: {0}")]
    Recording(#[from] crate::recording::RecordingError),
}

/// A stream of RGB-D frames.
pub trait Source {
    /// What this source is, for messages (`sim:seed=3`, `replay:DIR`).
    fn describe(&self) -> String;

    /// The intrinsics of the frames it delivers.
    fn intrinsics(&self) -> Intrinsics;

    /// Nominal frame rate, frames per second.
    fn frame_rate(&self) -> f64;

    /// Fills `frame` (and `annotation`, left empty when the truth is
    /// unknown) with the next frame; `Ok(false)` at the end of the stream.
    fn next_frame(
        &mut self,
        frame: &mut Frame,
        annotation: &mut Annotation,
    ) -> Result<bool, SourceError>;
}

/// How fast a source delivers frames.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Rate {
    /// As fast as frames can be produced.
    Unlimited,
    /// At most this many frames per second (sleeping in between).
    Fps(f64),
}

/// Sleeps so that successive [`Pacer::wait`] calls are one period apart;
/// a late frame does not make the next ones early (no catch-up bursts).
#[derive(Debug)]
pub struct Pacer {
    period: Option<Duration>,
    next: Option<Instant>,
}

impl Pacer {
    pub fn new(rate: Rate) -> Pacer {
        let period = match rate {
            Rate::Fps(f) if f.is_finite() && f > 0.0 => Some(Duration::from_secs_f64(1.0 / f)),
            _ => None,
        };
        Pacer { period, next: None }
    }

    /// Blocks until the next frame is due.
    pub fn wait(&mut self) {
        let Some(period) = self.period else { return };
        let now = Instant::now();
        if let Some(due) = self.next {
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        let base = self.next.map_or(now, |due| due.max(now));
        self.next = Some(base + period);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pacer_spaces_frames_by_the_period() {
        let mut p = Pacer::new(Rate::Fps(100.0));
        let start = Instant::now();
        for _ in 0..6 {
            p.wait();
        }
        // Five full periods must have passed (a lower bound only: a loaded
        // machine may take longer).
        assert!(start.elapsed() >= Duration::from_millis(50));
        let mut free = Pacer::new(Rate::Unlimited);
        free.wait();
        assert!(free.next.is_none());
    }
}
