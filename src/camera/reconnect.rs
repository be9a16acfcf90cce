//! A source that outlives its device: when the wrapped source fails (a
//! camera unplugged), [`Reconnecting`] reports the loss, keeps answering
//! quickly while the device is away (so the caller's other work goes on),
//! reopens it with backoff, and continues the frame numbering and clock
//! across the gap, counting the frames the gap cost.
//!
//! Generic over [`Source`]: the camera drivers use it, and the tests drive
//! it with the simulator made to fail and return.

use std::time::{Duration, Instant};

use super::{Source, SourceError};
use crate::annotation::Annotation;
use crate::frame::{Frame, Intrinsics};

/// How often to try to reopen a lost device.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RetryPolicy {
    /// First retry this long after the loss; doubled after each failure.
    pub initial: Duration,
    /// Longest wait between retries.
    pub max: Duration,
    /// Longest a [`Source::next_frame`] call blocks while the device is
    /// away before returning [`SourceError::Unavailable`].
    pub poll: Duration,
}

impl Default for RetryPolicy {
    /// 100 ms, doubling to 2 s; calls return at least every 100 ms.
    fn default() -> Self {
        RetryPolicy {
            initial: Duration::from_millis(100),
            max: Duration::from_secs(2),
            poll: Duration::from_millis(100),
        }
    }
}

/// What happened to the device so far.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ReconnectStats {
    pub disconnects: u64,
    pub reconnects: u64,
    /// Failed attempts to reopen.
    pub failed_attempts: u64,
    /// Frames the outages cost: each outage's length times the frame rate.
    pub gap_frames: u64,
}

/// A [`Source`] that reopens its device through `open` after a failure.
pub struct Reconnecting<S, O> {
    open: O,
    current: Option<S>,
    name: String,
    intrinsics: Intrinsics,
    frame_rate: f64,
    policy: RetryPolicy,
    backoff: Duration,
    next_attempt: Instant,
    lost_at: Option<Instant>,
    last_error: String,
    /// Last (sequence, timestamp) handed out.
    last_out: Option<(u64, u64)>,
    /// Where the next frame must continue, after a reconnect.
    resume_at: Option<(u64, u64)>,
    offset: (i64, i64),
    pub stats: ReconnectStats,
}

impl<S, O> Reconnecting<S, O>
where
    S: Source,
    O: FnMut() -> Result<S, SourceError>,
{
    /// Opens the device once (an error here is returned: no device at
    /// start is the user's to fix) and wraps it.
    pub fn new(mut open: O, policy: RetryPolicy) -> Result<Self, SourceError> {
        let first = open()?;
        Ok(Reconnecting {
            name: first.describe(),
            intrinsics: first.intrinsics(),
            frame_rate: first.frame_rate(),
            current: Some(first),
            open,
            policy,
            backoff: policy.initial,
            next_attempt: Instant::now(),
            lost_at: None,
            last_error: String::new(),
            last_out: None,
            resume_at: None,
            offset: (0, 0),
            stats: ReconnectStats::default(),
        })
    }

    /// Whether the device is connected now.
    pub fn is_connected(&self) -> bool {
        self.current.is_some()
    }

    fn restamp(&mut self, frame: &mut Frame) {
        if let Some((seq, ts)) = self.resume_at.take() {
            self.offset = (
                seq as i64 - frame.sequence as i64,
                ts as i64 - frame.timestamp_us as i64,
            );
        }
        frame.sequence = (frame.sequence as i64 + self.offset.0).max(0) as u64;
        frame.timestamp_us = (frame.timestamp_us as i64 + self.offset.1).max(0) as u64;
        self.last_out = Some((frame.sequence, frame.timestamp_us));
    }

    fn unavailable(&self) -> SourceError {
        SourceError::Unavailable {
            device: self.name.clone(),
            seconds: self.lost_at.map_or(0.0, |t| t.elapsed().as_secs_f64()),
            last_error: self.last_error.clone(),
        }
    }
}

impl<S, O> Source for Reconnecting<S, O>
where
    S: Source,
    O: FnMut() -> Result<S, SourceError>,
{
    fn describe(&self) -> String {
        self.name.clone()
    }

    fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    fn frame_rate(&self) -> f64 {
        self.frame_rate
    }

    fn next_frame(
        &mut self,
        frame: &mut Frame,
        annotation: &mut Annotation,
    ) -> Result<bool, SourceError> {
        if self.current.is_none() {
            let now = Instant::now();
            if now < self.next_attempt {
                std::thread::sleep((self.next_attempt - now).min(self.policy.poll));
                if Instant::now() < self.next_attempt {
                    return Err(self.unavailable());
                }
            }
            match (self.open)() {
                Ok(source) => {
                    if source.intrinsics() != self.intrinsics {
                        // Same device, other mode: the frames would not
                        // match the stream's intrinsics.
                        self.last_error = format!(
                            "reopened with intrinsics {:?}, the stream has {:?}",
                            source.intrinsics(),
                            self.intrinsics
                        );
                        self.stats.failed_attempts += 1;
                        self.next_attempt = Instant::now() + self.policy.max;
                        return Err(self.unavailable());
                    }
                    let gap = self.lost_at.map_or(Duration::ZERO, |t| t.elapsed());
                    let gap_frames = (gap.as_secs_f64() * self.frame_rate).round() as u64;
                    self.stats.reconnects += 1;
                    self.stats.gap_frames += gap_frames;
                    let (seq, ts) = self.last_out.unwrap_or((0, 0));
                    self.resume_at = Some((
                        seq + gap_frames.max(1),
                        ts + (gap.as_micros() as u64).max(1),
                    ));
                    self.current = Some(source);
                    self.lost_at = None;
                    self.backoff = self.policy.initial;
                }
                Err(e) => {
                    self.last_error = e.to_string();
                    self.stats.failed_attempts += 1;
                    self.backoff = (self.backoff * 2).min(self.policy.max);
                    self.next_attempt = Instant::now() + self.backoff;
                    return Err(self.unavailable());
                }
            }
        }
        let Some(source) = self.current.as_mut() else {
            return Err(self.unavailable());
        };
        match source.next_frame(frame, annotation) {
            Ok(true) => {
                self.restamp(frame);
                Ok(true)
            }
            Ok(false) => Ok(false),
            Err(e) => {
                self.current = None;
                self.stats.disconnects += 1;
                self.lost_at = Some(Instant::now());
                self.last_error = e.to_string();
                self.backoff = self.policy.initial;
                self.next_attempt = Instant::now() + self.backoff;
                Err(SourceError::Lost {
                    device: self.name.clone(),
                    cause: e.to_string(),
                })
            }
        }
    }
}
