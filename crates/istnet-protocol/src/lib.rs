//! istnet-protocol: the serial pose stream of istnet-edge
//! (docs/PROTOCOL.md), for the sender and for controller firmware.
//!
//! It owns the message types, their fixed little-endian layouts and the
//! quantisation of poses for the wire ([`messages`]), the framing (COBS
//! with a 0x00 delimiter, [`framing`]) and the CRC-16/IBM-3740 check.
//!
//! `no_std`, no allocation, no `unsafe`: the same code runs in a
//! Cortex-M controller. [`encode`] writes one framed message into a
//! caller's buffer ([`encode_frame`] into a `heapless::Vec`); [`Decoder`]
//! takes bytes as they arrive and yields messages, dropping (and
//! reporting) corrupt or oversized frames and resynchronising at the next
//! delimiter. Nothing here panics on any input.
#![no_std]
#![forbid(unsafe_code)]

pub mod framing;
pub mod messages;

pub use framing::{cobs_decode_in_place, cobs_encode, crc16_ibm3740};
pub use messages::{
    flags, matrix_from_quaternion, quaternion_from_matrix, EndOfFrame, Header, Message,
    MessageType, Placement, PoseMessage, Rotation, Status, QUATERNION_SCALE, SIZE_UNIT_M,
    TRANSLATION_UNIT_M,
};

/// Protocol version carried in every header.
pub const VERSION: u8 = 1;
/// Header: version, type, sequence (u16), timestamp (u64 µs).
pub const HEADER_LEN: usize = 12;
/// Trailing CRC.
pub const CRC_LEN: usize = 2;
/// Largest packet (header + body + CRC) a sender may emit.
pub const MAX_PACKET: usize = 250;
/// Largest frame on the wire: COBS adds one byte per 254 (so one here),
/// plus the 0x00 delimiter.
pub const MAX_FRAME: usize = MAX_PACKET + 2;
/// Largest COBS-encoded packet, a frame without its delimiter.
const MAX_ENCODED: usize = MAX_FRAME - 1;

/// Why a frame was dropped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DecodeError {
    /// More than [`MAX_FRAME`] − 1 bytes before a delimiter (a packet over
    /// [`MAX_PACKET`]).
    Oversized,
    /// Not valid COBS.
    Framing,
    /// Shorter than a header and a CRC.
    TooShort,
    /// CRC mismatch.
    Checksum,
    /// A version this decoder does not speak.
    UnsupportedVersion(u8),
    /// A known message type with a body shorter than its layout.
    Truncated(MessageType),
}

/// Why a message could not be encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EncodeError {
    /// The output buffer is smaller than the frame (at most [`MAX_FRAME`]).
    BufferTooSmall,
    /// A [`Message::Unknown`] (only decoders make those).
    UnknownType,
}

/// Encodes `message` as one frame (COBS + trailing 0x00) into `out`;
/// returns the number of bytes written.
pub fn encode(message: &Message, out: &mut [u8]) -> Result<usize, EncodeError> {
    let ty = message.message_type().ok_or(EncodeError::UnknownType)?;
    let mut packet = [0u8; MAX_PACKET];
    let body_len = message.write_body(&mut packet[HEADER_LEN..]);
    message.header().write(&mut packet[..HEADER_LEN], ty);
    let n = HEADER_LEN + body_len;
    let crc = crc16_ibm3740(&packet[..n]);
    packet[n..n + CRC_LEN].copy_from_slice(&crc.to_le_bytes());
    let encoded = cobs_encode(&packet[..n + CRC_LEN], out).ok_or(EncodeError::BufferTooSmall)?;
    let end = out.get_mut(encoded).ok_or(EncodeError::BufferTooSmall)?;
    *end = 0;
    Ok(encoded + 1)
}

/// Encodes `message` as one frame (COBS + trailing 0x00).
pub fn encode_frame(message: &Message) -> Result<heapless::Vec<u8, MAX_FRAME>, EncodeError> {
    let mut frame = [0u8; MAX_FRAME];
    let n = encode(message, &mut frame)?;
    heapless::Vec::from_slice(&frame[..n]).map_err(|_| EncodeError::BufferTooSmall)
}

/// A streaming decoder with a fixed buffer for the largest encoded packet.
#[derive(Clone, Debug)]
pub struct Decoder {
    buf: heapless::Vec<u8, MAX_ENCODED>,
    overflow: bool,
}

impl Default for Decoder {
    fn default() -> Self {
        Decoder::new()
    }
}

impl Decoder {
    pub const fn new() -> Decoder {
        Decoder {
            buf: heapless::Vec::new(),
            overflow: false,
        }
    }

    /// Feeds one byte; at a delimiter returns the frame's outcome. Empty
    /// frames (two delimiters in a row) yield nothing.
    pub fn push(&mut self, byte: u8) -> Option<Result<Message, DecodeError>> {
        if byte != 0 {
            if self.buf.push(byte).is_err() {
                self.overflow = true;
            }
            return None;
        }
        let overflow = core::mem::replace(&mut self.overflow, false);
        let outcome = if overflow {
            Some(Err(DecodeError::Oversized))
        } else if self.buf.is_empty() {
            None
        } else {
            Some(decode_frame(&mut self.buf))
        };
        self.buf.clear();
        outcome
    }
}

/// Decodes one COBS-encoded frame (without its delimiter), in place.
pub fn decode_frame(frame: &mut [u8]) -> Result<Message, DecodeError> {
    let n = cobs_decode_in_place(frame).ok_or(DecodeError::Framing)?;
    let packet = &frame[..n];
    if n < HEADER_LEN + CRC_LEN {
        return Err(DecodeError::TooShort);
    }
    let (data, crc) = packet.split_at(n - CRC_LEN);
    if crc16_ibm3740(data) != u16::from_le_bytes([crc[0], crc[1]]) {
        return Err(DecodeError::Checksum);
    }
    Message::parse(data)
}
