//! Message types and their byte layouts (little-endian, packed), with the
//! quantisation of poses for the wire.

use super::{DecodeError, HEADER_LEN, VERSION};

/// The message type byte.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MessageType {
    Pose = 0x01,
    EndOfFrame = 0x02,
    Status = 0x03,
}

/// Fields every message starts with (after the version and type bytes).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Header {
    /// Per-message counter, wrapping; a gap means lost messages.
    pub sequence: u16,
    /// Capture time of the frame the message is about, µs (source clock);
    /// for status messages the time it was sent.
    pub timestamp_us: u64,
}

impl Header {
    pub(super) fn write(&self, out: &mut [u8], ty: MessageType) {
        out[0] = VERSION;
        out[1] = ty as u8;
        out[2..4].copy_from_slice(&self.sequence.to_le_bytes());
        out[4..12].copy_from_slice(&self.timestamp_us.to_le_bytes());
    }
}

/// Quaternion components are `round(q · 32767)` as i16.
pub const QUATERNION_SCALE: f64 = 32767.0;
/// Translation unit: micrometres, i32 (±2147 m).
pub const TRANSLATION_UNIT_M: f64 = 1e-6;
/// Size unit: 0.1 mm, u16 (up to 6.5535 m).
pub const SIZE_UNIT_M: f64 = 1e-4;

/// Flags of a pose message.
pub mod flags {
    /// The object is symmetric about its y axis: rotation about y is
    /// undetermined (bottle, bowl, can, mug without a visible handle).
    pub const SYMMETRIC: u8 = 1 << 0;
    /// `object_id` is tracked: the same object keeps it across frames.
    pub const TRACKED: u8 = 1 << 1;
    /// The pose is ground truth (replayed labels), not an estimate.
    pub const GROUND_TRUTH: u8 = 1 << 2;
}

/// One object's pose, as quantised on the wire (32-byte body).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PoseMessage {
    pub object_id: u16,
    /// Category index 0..=5 (bottle, bowl, camera, can, laptop, mug).
    pub category: u8,
    pub flags: u8,
    /// Unit quaternion (w, x, y, z), each `round(q · 32767)`, w >= 0.
    pub quaternion: [i16; 4],
    /// Camera-frame translation, micrometres.
    pub translation_um: [i32; 3],
    /// Tight-box extents, 0.1 mm units.
    pub size_100um: [u16; 3],
    /// Confidence 0..=65535 meaning 0..=1.
    pub confidence: u16,
}

/// End of one camera frame's poses (5-byte body).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EndOfFrame {
    pub frame_sequence: u32,
    /// Pose messages sent for this frame.
    pub objects: u8,
}

/// Heartbeat with the pipeline's counters (20-byte body).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Status {
    pub uptime_ms: u32,
    pub frames: u32,
    /// Camera frames dropped before inference (latest wins).
    pub dropped_frames: u32,
    /// Messages dropped on the serial line (slow line, port gone).
    pub dropped_messages: u32,
    /// Errors (bad input, camera or port failures), all kinds together.
    pub errors: u32,
}

/// A decoded or to-be-encoded message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Message {
    Pose(Header, PoseMessage),
    EndOfFrame(Header, EndOfFrame),
    Status(Header, Status),
    /// A message type this decoder does not know (skipped, not an error:
    /// newer senders may add types).
    Unknown {
        header: Header,
        type_byte: u8,
        body_len: u8,
    },
}

const POSE_BODY: usize = 32;
const EOF_BODY: usize = 5;
const STATUS_BODY: usize = 20;

fn le_u16(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn le_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

impl Message {
    pub fn header(&self) -> Header {
        match *self {
            Message::Pose(h, _) | Message::EndOfFrame(h, _) | Message::Status(h, _) => h,
            Message::Unknown { header, .. } => header,
        }
    }

    /// The type byte of this message; `None` for `Unknown`, whose body is
    /// not kept and which therefore cannot be encoded.
    pub fn message_type(&self) -> Option<MessageType> {
        match self {
            Message::Pose(..) => Some(MessageType::Pose),
            Message::EndOfFrame(..) => Some(MessageType::EndOfFrame),
            Message::Status(..) => Some(MessageType::Status),
            Message::Unknown { .. } => None,
        }
    }

    /// Writes the body into `out` (at least 32 bytes); returns its length
    /// (0 for `Unknown`).
    pub(super) fn write_body(&self, out: &mut [u8]) -> usize {
        match self {
            Message::Pose(_, p) => {
                out[0..2].copy_from_slice(&p.object_id.to_le_bytes());
                out[2] = p.category;
                out[3] = p.flags;
                for (i, q) in p.quaternion.iter().enumerate() {
                    out[4 + 2 * i..6 + 2 * i].copy_from_slice(&q.to_le_bytes());
                }
                for (i, t) in p.translation_um.iter().enumerate() {
                    out[12 + 4 * i..16 + 4 * i].copy_from_slice(&t.to_le_bytes());
                }
                for (i, s) in p.size_100um.iter().enumerate() {
                    out[24 + 2 * i..26 + 2 * i].copy_from_slice(&s.to_le_bytes());
                }
                out[30..32].copy_from_slice(&p.confidence.to_le_bytes());
                POSE_BODY
            }
            Message::EndOfFrame(_, e) => {
                out[0..4].copy_from_slice(&e.frame_sequence.to_le_bytes());
                out[4] = e.objects;
                EOF_BODY
            }
            Message::Status(_, s) => {
                let fields = [
                    s.uptime_ms,
                    s.frames,
                    s.dropped_frames,
                    s.dropped_messages,
                    s.errors,
                ];
                for (i, v) in fields.iter().enumerate() {
                    out[4 * i..4 * i + 4].copy_from_slice(&v.to_le_bytes());
                }
                STATUS_BODY
            }
            Message::Unknown { .. } => 0,
        }
    }

    /// Parses a checked packet without its CRC (header + body).
    pub(super) fn parse(data: &[u8]) -> Result<Message, DecodeError> {
        if data[0] != VERSION {
            return Err(DecodeError::UnsupportedVersion(data[0]));
        }
        let header = Header {
            sequence: le_u16(data, 2),
            timestamp_us: u64::from_le_bytes(core::array::from_fn(|i| data[4 + i])),
        };
        let body = &data[HEADER_LEN..];
        // Bodies longer than the layout carry fields of later minor
        // revisions: they are ignored. Shorter ones are errors.
        let need = |ty: MessageType, len: usize| {
            if body.len() < len {
                Err(DecodeError::Truncated(ty))
            } else {
                Ok(())
            }
        };
        match data[1] {
            0x01 => {
                need(MessageType::Pose, POSE_BODY)?;
                Ok(Message::Pose(
                    header,
                    PoseMessage {
                        object_id: le_u16(body, 0),
                        category: body[2],
                        flags: body[3],
                        quaternion: core::array::from_fn(|i| le_u16(body, 4 + 2 * i) as i16),
                        translation_um: core::array::from_fn(|i| le_u32(body, 12 + 4 * i) as i32),
                        size_100um: core::array::from_fn(|i| le_u16(body, 24 + 2 * i)),
                        confidence: le_u16(body, 30),
                    },
                ))
            }
            0x02 => {
                need(MessageType::EndOfFrame, EOF_BODY)?;
                Ok(Message::EndOfFrame(
                    header,
                    EndOfFrame {
                        frame_sequence: le_u32(body, 0),
                        objects: body[4],
                    },
                ))
            }
            0x03 => {
                need(MessageType::Status, STATUS_BODY)?;
                let f = |i: usize| le_u32(body, 4 * i);
                Ok(Message::Status(
                    header,
                    Status {
                        uptime_ms: f(0),
                        frames: f(1),
                        dropped_frames: f(2),
                        dropped_messages: f(3),
                        errors: f(4),
                    },
                ))
            }
            other => Ok(Message::Unknown {
                header,
                type_byte: other,
                body_len: body.len() as u8,
            }),
        }
    }
}

/// A rotation matrix, row-major: `p_camera = R · p_object + t`.
pub type Rotation = [[f64; 3]; 3];

/// Where an object's box is, in SI units: what a [`PoseMessage`] carries
/// besides its identifiers, before quantisation and after it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Placement {
    /// Object (canonical) frame to camera frame.
    pub rotation: Rotation,
    /// Camera-frame translation of the box centre, metres.
    pub translation_m: [f64; 3],
    /// The box's extents along the object's x, y, z, metres.
    pub size_m: [f64; 3],
}

/// The unit quaternion (w, x, y, z) of a rotation matrix, w >= 0
/// (Shepperd's method: pivot on the largest diagonal term).
pub fn quaternion_from_matrix(m: &Rotation) -> [f64; 4] {
    let trace = m[0][0] + m[1][1] + m[2][2];
    let q = if trace > 0.0 {
        let s = 2.0 * libm::sqrt(1.0 + trace);
        [
            0.25 * s,
            (m[2][1] - m[1][2]) / s,
            (m[0][2] - m[2][0]) / s,
            (m[1][0] - m[0][1]) / s,
        ]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = 2.0 * libm::sqrt(1.0 + m[0][0] - m[1][1] - m[2][2]);
        [
            (m[2][1] - m[1][2]) / s,
            0.25 * s,
            (m[0][1] + m[1][0]) / s,
            (m[0][2] + m[2][0]) / s,
        ]
    } else if m[1][1] > m[2][2] {
        let s = 2.0 * libm::sqrt(1.0 + m[1][1] - m[0][0] - m[2][2]);
        [
            (m[0][2] - m[2][0]) / s,
            (m[0][1] + m[1][0]) / s,
            0.25 * s,
            (m[1][2] + m[2][1]) / s,
        ]
    } else {
        let s = 2.0 * libm::sqrt(1.0 + m[2][2] - m[0][0] - m[1][1]);
        [
            (m[1][0] - m[0][1]) / s,
            (m[0][2] + m[2][0]) / s,
            (m[1][2] + m[2][1]) / s,
            0.25 * s,
        ]
    };
    let n = libm::sqrt(q.iter().map(|v| v * v).sum::<f64>());
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    q.map(|v| sign * v / n)
}

/// The rotation matrix of a unit quaternion (w, x, y, z).
pub fn matrix_from_quaternion(q: [f64; 4]) -> Rotation {
    let [w, x, y, z] = q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Rounds to the nearest integer and saturates into `lo..=hi`.
fn quantise(v: f64, lo: f64, hi: f64) -> f64 {
    let r = libm::round(v);
    if r.is_nan() {
        0.0
    } else {
        r.clamp(lo, hi)
    }
}

impl PoseMessage {
    /// Quantises a placement for the wire. Translations beyond ±2147 m
    /// and sizes beyond 6.55 m saturate; `confidence` is clamped to 0..=1.
    pub fn quantise(
        object_id: u16,
        category: u8,
        flags: u8,
        placement: &Placement,
        confidence: f64,
    ) -> PoseMessage {
        let q = quaternion_from_matrix(&placement.rotation);
        let mut quaternion = q.map(|v| quantise(v * QUATERNION_SCALE, -32767.0, 32767.0) as i16);
        // q and −q are the same rotation: w ≥ 0 picks one, and where w is
        // 0 on the wire, the first non-zero of x, y, z is positive.
        if quaternion[0] == 0
            && quaternion[1..]
                .iter()
                .find(|&&v| v != 0)
                .is_some_and(|&v| v < 0)
        {
            quaternion = quaternion.map(|v| -v);
        }
        PoseMessage {
            object_id,
            category,
            flags,
            quaternion,
            translation_um: placement
                .translation_m
                .map(|v| quantise(v / TRANSLATION_UNIT_M, i32::MIN as f64, i32::MAX as f64) as i32),
            size_100um: placement
                .size_m
                .map(|v| quantise(v / SIZE_UNIT_M, 0.0, 65535.0) as u16),
            confidence: quantise(confidence.clamp(0.0, 1.0) * 65535.0, 0.0, 65535.0) as u16,
        }
    }

    /// The placement this message describes; `None` for a zero
    /// quaternion (no rotation can be read from it).
    pub fn placement(&self) -> Option<Placement> {
        let q = self.quaternion.map(|v| v as f64 / QUATERNION_SCALE);
        let n = libm::sqrt(q.iter().map(|v| v * v).sum::<f64>());
        if n == 0.0 {
            return None;
        }
        Some(Placement {
            rotation: matrix_from_quaternion(q.map(|v| v / n)),
            translation_m: self.translation_um.map(|v| v as f64 * TRANSLATION_UNIT_M),
            size_m: self.size_100um.map(|v| v as f64 * SIZE_UNIT_M),
        })
    }

    pub fn confidence(&self) -> f64 {
        self.confidence as f64 / 65535.0
    }
}
