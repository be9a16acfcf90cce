//! Framing: Consistent Overhead Byte Stuffing (Cheshire and Baker, 1999),
//! which removes every 0x00 from a packet so that 0x00 can delimit frames
//! (the `cobs` crate), and the packet's CRC-16/IBM-3740, also known as
//! CRC-16/CCITT-FALSE: width 16, polynomial 0x1021, initial value 0xFFFF,
//! no reflection, no final XOR (the `crc` crate, without a lookup table:
//! a few bytes of code for small controllers, fast enough for 250-byte
//! packets).

const CRC: crc::Crc<u16, crc::NoTable> = crc::Crc::<u16, crc::NoTable>::new(&crc::CRC_16_IBM_3740);

/// The CRC-16/IBM-3740 of `data` (check value, the CRC of ASCII
/// "123456789": 0x29B1).
pub fn crc16_ibm3740(data: &[u8]) -> u16 {
    CRC.checksum(data)
}

/// COBS-encodes `input` into `out` (without a delimiter); returns the
/// encoded length, or `None` when `out` is too small
/// (it needs `input.len() + input.len() / 254 + 1` bytes).
pub fn cobs_encode(input: &[u8], out: &mut [u8]) -> Option<usize> {
    cobs::try_encode(input, out).ok()
}

/// Decodes a COBS frame (without its delimiter) in place; returns the
/// decoded length, or `None` if the frame is not valid COBS (empty, a
/// 0x00 byte, or a code that runs past the end).
pub fn cobs_decode_in_place(buf: &mut [u8]) -> Option<usize> {
    if buf.contains(&0) {
        return None;
    }
    cobs::decode_in_place(buf).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_catalogue_check_value() {
        assert_eq!(crc16_ibm3740(b"123456789"), 0x29B1);
        assert_eq!(crc16_ibm3740(b""), 0xFFFF);
    }

    /// Examples from the COBS paper and the usual reference table.
    #[test]
    fn known_encodings() {
        let cases: [(&[u8], &[u8]); 5] = [
            (&[0x00], &[0x01, 0x01]),
            (&[0x00, 0x00], &[0x01, 0x01, 0x01]),
            (&[0x11, 0x22, 0x00, 0x33], &[0x03, 0x11, 0x22, 0x02, 0x33]),
            (&[0x11, 0x22, 0x33, 0x44], &[0x05, 0x11, 0x22, 0x33, 0x44]),
            (&[0x11, 0x00, 0x00, 0x00], &[0x02, 0x11, 0x01, 0x01, 0x01]),
        ];
        for (raw, enc) in cases {
            let mut out = [0u8; 16];
            let n = cobs_encode(raw, &mut out).expect("fits");
            assert_eq!(&out[..n], enc);
            let mut back = [0u8; 16];
            back[..n].copy_from_slice(enc);
            let m = cobs_decode_in_place(&mut back[..n]).expect("valid");
            assert_eq!(&back[..m], raw);
        }
    }

    #[test]
    fn long_runs_without_zero() {
        let raw: [u8; 300] = core::array::from_fn(|i| (i % 255) as u8 + 1);
        let mut out = [0u8; 310];
        let n = cobs_encode(&raw, &mut out).expect("fits");
        assert_eq!(n, 300 + 2);
        assert!(out[..n].iter().all(|&b| b != 0));
        let m = cobs_decode_in_place(&mut out[..n]).expect("valid");
        assert_eq!(&out[..m], &raw[..]);
    }

    #[test]
    fn invalid_frames_are_rejected_and_small_buffers_refused() {
        assert_eq!(cobs_decode_in_place(&mut [0x05, 0x11]), None);
        assert_eq!(cobs_decode_in_place(&mut [0x03, 0x00, 0x11]), None);
        assert_eq!(cobs_encode(&[1, 2, 3], &mut [0u8; 3]), None);
        assert_eq!(cobs_encode(&[1, 2, 3], &mut []), None);
    }
}
