//! Pose outputs. [`PoseStream`] turns one frame's poses into the framed
//! messages of docs/PROTOCOL.md (poses, then end of frame, and a status
//! heartbeat at least once a second), reusing one byte buffer; a [`Wire`]
//! (a serial port, a file, standard output) takes those bytes.

pub mod serial;

use std::io::Write;

use anyhow::Context;

use crate::spec::OutputSpec;
use serial::SerialSink;

use crate::annotation::InstanceLabel;
use crate::pose::Pose;
use crate::protocol::{self, flags, EndOfFrame, Header, Message, Status, MAX_FRAME};

/// Where protocol bytes go.
pub enum Wire {
    Serial(SerialSink),
    Writer(Box<dyn Write + Send>),
}

impl Wire {
    /// Opens `spec` (a JSON lines spec is refused: it is not a wire).
    pub fn open(spec: &OutputSpec) -> anyhow::Result<Wire> {
        Ok(match spec {
            OutputSpec::Stdout => Wire::Writer(Box::new(std::io::stdout())),
            OutputSpec::File(path) => Wire::Writer(Box::new(
                std::fs::File::create(path)
                    .with_context(|| format!("creating {}", path.display()))?,
            )),
            OutputSpec::Serial(config) => Wire::Serial(SerialSink::start(config.clone())),
            OutputSpec::JsonLines(_) => {
                anyhow::bail!("JSON lines are not protocol bytes: serial:, file: or - here")
            }
        })
    }

    /// Writes (or, to a serial port, queues) one frame's bytes.
    pub fn send(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        match self {
            Wire::Serial(sink) => {
                sink.send(bytes);
                Ok(())
            }
            Wire::Writer(w) => w.write_all(bytes).and_then(|()| w.flush()),
        }
    }

    /// Messages that did not reach the line (serial ports).
    pub fn dropped(&self) -> u64 {
        match self {
            Wire::Serial(sink) => sink.stats().dropped(),
            Wire::Writer(_) => 0,
        }
    }

    /// Closes the port (one last try at what is pending); what the serial
    /// sink did, for the summary.
    pub fn close(self) -> Option<serial::SinkStats> {
        match self {
            Wire::Serial(sink) => Some(sink.close()),
            Wire::Writer(_) => None,
        }
    }
}

/// One object of a frame as it goes out.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReportedPose {
    pub object_id: u16,
    pub pose: Pose,
    pub confidence: f64,
    /// [`protocol::flags`] bits.
    pub flags: u8,
}

impl ReportedPose {
    /// A labelled instance as a ground-truth pose (flag GROUND_TRUTH, and
    /// SYMMETRIC when the label is); `None` for a distractor.
    pub fn ground_truth(label: &InstanceLabel) -> Option<ReportedPose> {
        let symmetric = if label.is_symmetric() {
            flags::SYMMETRIC
        } else {
            0
        };
        Some(ReportedPose {
            object_id: label.id as u16,
            pose: label.pose()?,
            confidence: 1.0,
            flags: flags::GROUND_TRUTH | symmetric,
        })
    }
}

/// The pipeline counters a status message reports.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    pub frames: u32,
    pub dropped_frames: u32,
    pub dropped_messages: u32,
    pub errors: u32,
}

/// Heartbeat period on the stream's clock.
pub const STATUS_PERIOD_US: u64 = 1_000_000;

/// Encodes frames of poses into protocol bytes; keeps the message sequence
/// counter and the heartbeat clock.
#[derive(Debug, Default)]
pub struct PoseStream {
    sequence: u16,
    start_us: Option<u64>,
    last_status_us: Option<u64>,
    bytes: Vec<u8>,
}

impl PoseStream {
    pub fn new() -> PoseStream {
        PoseStream::default()
    }

    fn header(&self, timestamp_us: u64) -> Header {
        Header {
            sequence: self.sequence,
            timestamp_us,
        }
    }

    fn push(&mut self, message: Message) {
        let mut frame = [0u8; MAX_FRAME];
        // Known message types always fit MAX_FRAME: encoding cannot fail.
        if let Ok(n) = protocol::encode(&message, &mut frame) {
            self.bytes.extend_from_slice(&frame[..n]);
            self.sequence = self.sequence.wrapping_add(1);
        }
    }

    /// Encodes one camera frame: a pose message per object, at most 255,
    /// then its end-of-frame, and a status message when a second of stream
    /// time has passed since the last. Returns the bytes to send (valid
    /// until the next call).
    pub fn frame(
        &mut self,
        frame_sequence: u64,
        timestamp_us: u64,
        poses: &[ReportedPose],
        counters: &Counters,
    ) -> &[u8] {
        self.bytes.clear();
        let start = *self.start_us.get_or_insert(timestamp_us);
        let sent = poses.len().min(u8::MAX as usize);
        for p in &poses[..sent] {
            let body = p.pose.to_message(p.object_id, p.confidence, p.flags);
            self.push(Message::Pose(self.header(timestamp_us), body));
        }
        let end = EndOfFrame {
            frame_sequence: frame_sequence as u32,
            objects: sent as u8,
        };
        self.push(Message::EndOfFrame(self.header(timestamp_us), end));
        let due = self
            .last_status_us
            .is_none_or(|last| timestamp_us.saturating_sub(last) >= STATUS_PERIOD_US);
        if due {
            self.push_status(start, timestamp_us, counters);
        }
        &self.bytes
    }

    /// A status message alone, at `timestamp_us` on the stream's clock:
    /// the heartbeat while no frames arrive. Returns its bytes (valid
    /// until the next call).
    pub fn status(&mut self, timestamp_us: u64, counters: &Counters) -> &[u8] {
        self.bytes.clear();
        let start = *self.start_us.get_or_insert(timestamp_us);
        self.push_status(start, timestamp_us, counters);
        &self.bytes
    }

    fn push_status(&mut self, start: u64, timestamp_us: u64, counters: &Counters) {
        self.last_status_us = Some(timestamp_us);
        let status = Status {
            uptime_ms: (timestamp_us.saturating_sub(start) / 1000) as u32,
            frames: counters.frames,
            dropped_frames: counters.dropped_frames,
            dropped_messages: counters.dropped_messages,
            errors: counters.errors,
        };
        self.push(Message::Status(self.header(timestamp_us), status));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::{Mat3, Vec3};
    use crate::pose::Category;
    use crate::protocol::Decoder;

    #[test]
    fn frames_carry_poses_then_end_of_frame_and_a_heartbeat_each_second() {
        let pose = Pose {
            category: Category::Can,
            rotation: Mat3::rot_y(0.3),
            translation: Vec3::new(0.0, 0.1, 0.7),
            size: Vec3::new(0.06, 0.12, 0.06),
        };
        let objects = [
            ReportedPose {
                object_id: 1,
                pose,
                confidence: 1.0,
                flags: 0,
            },
            ReportedPose {
                object_id: 2,
                pose,
                confidence: 0.5,
                flags: 0,
            },
        ];
        let mut stream = PoseStream::new();
        let mut decoder = Decoder::new();
        let mut kinds = Vec::new();
        for (i, t) in [0u64, 500_000, 1_000_000].into_iter().enumerate() {
            let bytes = stream
                .frame(i as u64, t, &objects, &Counters::default())
                .to_vec();
            for b in bytes {
                if let Some(r) = decoder.push(b) {
                    let m = r.expect("valid message");
                    assert_eq!(m.header().timestamp_us, t);
                    kinds.push((m.header().sequence, m.message_type().map(|t| t as u8)));
                }
            }
        }
        let types: Vec<u8> = kinds.iter().filter_map(|k| k.1).collect();
        assert_eq!(types, [1, 1, 2, 3, 1, 1, 2, 1, 1, 2, 3]);
        let seqs: Vec<u16> = kinds.iter().map(|k| k.0).collect();
        assert_eq!(seqs, (0..11).collect::<Vec<u16>>());
    }
}
