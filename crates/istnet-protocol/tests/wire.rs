//! The serial codec against the test vectors of docs/PROTOCOL.md. The
//! vectors were computed independently of this code, in Python from the
//! document's layouts (`struct.pack('<...')`, CRC by `binascii.crc_hqx(data,
//! 0xFFFF)`, COBS by the paper's algorithm).

use istnet_protocol::{
    encode, flags, DecodeError, Decoder, EncodeError, EndOfFrame, Header, Message, MessageType,
    PoseMessage, Status, MAX_FRAME, MAX_PACKET,
};

fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).expect("hex byte"))
        .collect()
}

const POSE_FRAME: &str = "04 01 01 01 04 40 42 0f 01 01 01 01 02 07 05 05 02 82 5a 01 03 82 5a 01 04 a0 86 01 05 b0 3c ff ff 03 35 0c 0b 20 03 e8 03 84 03 66 e6 14 89 00";
const EOF_FRAME: &str = "04 01 02 02 04 40 42 0f 01 01 01 01 02 2a 01 01 04 01 cc 8e 00";
const STATUS_FRAME: &str = "04 01 03 03 04 a0 25 26 01 01 01 01 03 c4 09 01 02 4b 01 01 02 03 01 01 02 01 01 01 01 01 01 01 03 3c 38 00";

fn pose_message() -> Message {
    Message::Pose(
        Header {
            sequence: 1,
            timestamp_us: 1_000_000,
        },
        PoseMessage {
            object_id: 7,
            category: 5,
            flags: flags::TRACKED,
            quaternion: [23170, 0, 23170, 0],
            translation_um: [100_000, -50_000, 800_000],
            size_100um: [800, 1000, 900],
            confidence: 58982,
        },
    )
}

fn eof_message() -> Message {
    Message::EndOfFrame(
        Header {
            sequence: 2,
            timestamp_us: 1_000_000,
        },
        EndOfFrame {
            frame_sequence: 42,
            objects: 1,
        },
    )
}

fn status_message() -> Message {
    Message::Status(
        Header {
            sequence: 3,
            timestamp_us: 2_500_000,
        },
        Status {
            uptime_ms: 2500,
            frames: 75,
            dropped_frames: 3,
            dropped_messages: 1,
            errors: 0,
        },
    )
}

fn vectors() -> [(Message, Vec<u8>); 3] {
    [
        (pose_message(), hex(POSE_FRAME)),
        (eof_message(), hex(EOF_FRAME)),
        (status_message(), hex(STATUS_FRAME)),
    ]
}

fn decode_all(bytes: &[u8]) -> Vec<Result<Message, DecodeError>> {
    let mut d = Decoder::new();
    bytes.iter().filter_map(|&b| d.push(b)).collect()
}

#[test]
fn encoder_produces_the_test_vectors() {
    for (msg, frame) in vectors() {
        let mut out = [0u8; MAX_FRAME];
        let n = encode(&msg, &mut out).expect("encode");
        assert_eq!(&out[..n], &frame[..], "{msg:?}");
    }
    let mut small = [0u8; 10];
    assert_eq!(
        encode(&pose_message(), &mut small),
        Err(EncodeError::BufferTooSmall)
    );
}

#[test]
fn decoder_reads_the_test_vectors() {
    for (msg, frame) in vectors() {
        assert_eq!(decode_all(&frame), vec![Ok(msg)]);
    }
}

#[test]
fn garbage_and_corrupted_frames_are_dropped_exactly() {
    let mut stream = vec![0x13, 0x37, 0xFF, 0x00];
    stream.extend(hex(POSE_FRAME));
    let mut bad = hex(EOF_FRAME);
    bad[7] ^= 0x10; // one flipped bit
    stream.extend(&bad);
    stream.extend(hex(STATUS_FRAME));
    stream.extend([0x00, 0x00]); // empty frames: nothing
    let mut cut = hex(POSE_FRAME);
    cut.drain(10..20); // bytes lost on the line
    stream.extend(&cut);
    stream.extend(hex(EOF_FRAME));
    let out = decode_all(&stream);
    assert_eq!(out.len(), 6, "{out:?}");
    assert!(out[0].is_err(), "leading garbage is one bad frame");
    assert_eq!(out[1], Ok(pose_message()));
    assert_eq!(out[2], Err(DecodeError::Checksum));
    assert_eq!(out[3], Ok(status_message()));
    assert!(out[4].is_err());
    assert_eq!(out[5], Ok(eof_message()));
}

#[test]
fn oversized_frames_are_rejected_then_the_stream_resumes() {
    let mut stream = vec![0x5A; MAX_FRAME + 40];
    stream.push(0);
    stream.extend(hex(STATUS_FRAME));
    assert_eq!(
        decode_all(&stream),
        vec![Err(DecodeError::Oversized), Ok(status_message())]
    );
}

#[test]
fn packets_of_250_bytes_pass_and_of_251_are_oversized() {
    // A status header and a body padded with non-zero bytes (unknown
    // trailing bytes are allowed), so COBS adds exactly one code byte.
    for (len, ok) in [(MAX_PACKET, true), (MAX_PACKET + 1, false)] {
        let mut raw = status_packet();
        raw.resize(len - 2, 0x11);
        let frame = frame_packet(&raw);
        assert_eq!(frame.len(), len + 2, "frame of a {len}-byte packet");
        let got = decode_all(&frame);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].is_ok(), ok, "{len}-byte packet: {:?}", got[0]);
        if !ok {
            assert_eq!(got[0], Err(DecodeError::Oversized));
        }
    }
}

/// The status test vector's packet without its CRC (header + body).
fn status_packet() -> Vec<u8> {
    let mut frame = hex(STATUS_FRAME);
    frame.pop();
    let n = istnet_protocol::cobs_decode_in_place(&mut frame).expect("COBS");
    frame.truncate(n - 2);
    frame
}

/// COBS-frames a raw packet (header + body), appending a correct CRC.
fn frame_packet(packet: &[u8]) -> Vec<u8> {
    let mut p = packet.to_vec();
    p.extend(istnet_protocol::crc16_ibm3740(packet).to_le_bytes());
    let mut out = vec![0u8; p.len() + 2];
    let n = istnet_protocol::cobs_encode(&p, &mut out).expect("fits");
    out.truncate(n);
    out.push(0);
    out
}

#[test]
fn versions_unknown_types_and_short_bodies() {
    let mut header = vec![1u8, 0x7E, 9, 0, 1, 0, 0, 0, 0, 0, 0, 0];
    let out = decode_all(&frame_packet(&[&header[..], &[1, 2, 3]].concat()));
    assert_eq!(
        out,
        vec![Ok(Message::Unknown {
            header: Header {
                sequence: 9,
                timestamp_us: 1
            },
            type_byte: 0x7E,
            body_len: 3
        })]
    );
    header[1] = 0x01; // a pose with 4 body bytes
    let out = decode_all(&frame_packet(&[&header[..], &[1, 2, 3, 4]].concat()));
    assert_eq!(out, vec![Err(DecodeError::Truncated(MessageType::Pose))]);
    header[0] = 2;
    let out = decode_all(&frame_packet(&header));
    assert_eq!(out, vec![Err(DecodeError::UnsupportedVersion(2))]);
    // A later minor revision may append fields: they are ignored.
    let mut longer = hex("01 02 02 00 40 42 0f 00 00 00 00 00 2a 00 00 00 01");
    longer.extend([0xAA, 0xBB]);
    assert_eq!(decode_all(&frame_packet(&longer)), vec![Ok(eof_message())]);
    let unknown = Message::Unknown {
        header: Header::default(),
        type_byte: 9,
        body_len: 0,
    };
    assert_eq!(
        encode(&unknown, &mut [0u8; MAX_FRAME]),
        Err(EncodeError::UnknownType)
    );
}

#[test]
fn random_bytes_never_panic_and_are_almost_never_accepted() {
    let mut d = Decoder::new();
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let (mut frames, mut accepted) = (0, 0);
    for _ in 0..200_000 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        // Mostly non-zero bytes with frequent delimiters.
        let b = if x.is_multiple_of(23) {
            0
        } else {
            (x >> 24) as u8
        };
        if let Some(r) = d.push(b) {
            frames += 1;
            accepted += r.is_ok() as u32;
        }
    }
    // The CRC lets about 1 in 65536 random frames through.
    assert!(frames > 5000, "{frames}");
    assert!(accepted <= 2, "{accepted} random frames accepted");
}
