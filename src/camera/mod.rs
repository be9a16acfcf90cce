//! Frame sources: the [`Source`] trait every camera, recording and the
//! simulator implement, and the pacing that plays them at a frame rate.
//!
//! A source fills a caller's [`Frame`] and [`Annotation`] in place, so a
//! pipeline that reuses them allocates nothing per frame for pixels.
//! [`convert`] turns device buffers into frames, [`capture`] runs a source
//! on its own thread over a frame pool, [`Reconnecting`] survives a camera
//! being unplugged; [`MemorySource`] plays frames held in memory;
//! `realsense` and `oak` are the camera drivers (docs/CAMERAS.md).

pub mod capture;
pub mod convert;
mod memory;
#[cfg(feature = "oak")]
pub mod oak;
#[cfg(feature = "realsense")]
pub mod realsense;
mod reconnect;
mod replay;
mod sim;

use std::time::{Duration, Instant};

use crate::annotation::Annotation;
use crate::frame::{Frame, Intrinsics};

pub use memory::MemorySource;
pub use reconnect::{ReconnectStats, Reconnecting, RetryPolicy};
pub use replay::{ReplayRate, ReplaySource};
pub use sim::SimSource;

/// Image size and frame rate asked of a camera.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CameraMode {
    pub width: u32,
    pub height: u32,
    pub fps: u32,
}

impl Default for CameraMode {
    /// 640x480 at 30 fps: the network's input size, on every supported
    /// camera.
    fn default() -> Self {
        CameraMode {
            width: 640,
            height: 480,
            fps: 30,
        }
    }
}

impl std::fmt::Display for CameraMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{} at {} fps", self.width, self.height, self.fps)
    }
}

/// A camera a driver can see.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DeviceInfo {
    /// `realsense` or `oak`.
    pub driver: &'static str,
    /// Model name as the device reports it.
    pub name: String,
    /// What selects it: the serial number (RealSense) or MX id (OAK).
    pub id: String,
}

/// Why a source could not deliver a frame.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error(transparent)]
    Recording(#[from] crate::recording::RecordingError),
    /// A device could not be found, opened or configured, or failed; the
    /// message names what was asked for and what was found.
    #[error("{0}")]
    Device(String),
    /// A device buffer did not convert (size, stride, format).
    #[error("{device}: {error}")]
    Convert {
        device: String,
        error: convert::ConvertError,
    },
    /// The device was lost mid-stream (see [`Reconnecting`]).
    #[error("{device}: lost ({cause}); reconnecting")]
    Lost { device: String, cause: String },
    /// The device is still away; `seconds` since it was lost.
    #[error("{device}: unavailable for {seconds:.1} s (last error: {last_error})")]
    Unavailable {
        device: String,
        seconds: f64,
        last_error: String,
    },
}

impl SourceError {
    /// A [`SourceError::Device`] saying `what`.
    pub fn device(what: impl std::fmt::Display) -> SourceError {
        SourceError::Device(what.to_string())
    }

    /// Whether the source may deliver again (a lost device being
    /// reconnected): the caller keeps going and asks again.
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            SourceError::Lost { .. } | SourceError::Unavailable { .. }
        )
    }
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

/// A boxed source is a source (the CLI picks one at run time).
impl<S: Source + ?Sized> Source for Box<S> {
    fn describe(&self) -> String {
        (**self).describe()
    }

    fn intrinsics(&self) -> Intrinsics {
        (**self).intrinsics()
    }

    fn frame_rate(&self) -> f64 {
        (**self).frame_rate()
    }

    fn next_frame(
        &mut self,
        frame: &mut Frame,
        annotation: &mut Annotation,
    ) -> Result<bool, SourceError> {
        (**self).next_frame(frame, annotation)
    }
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
