//! Consistent Overhead Byte Stuffing (Cheshire and Baker, 1999): removes
//! every 0x00 from a packet so that 0x00 can delimit frames.

/// COBS-encodes `input` into `out` (without a delimiter); returns the
/// encoded length, or `None` when `out` is too small
/// (it needs `input.len() + input.len() / 254 + 1` bytes).
pub fn cobs_encode(input: &[u8], out: &mut [u8]) -> Option<usize> {
    let mut code_at = 0;
    let mut w = 1;
    let mut code: u8 = 1;
    if out.is_empty() {
        return None;
    }
    for &b in input {
        if b == 0 {
            *out.get_mut(code_at)? = code;
            code_at = w;
            w += 1;
            code = 1;
        } else {
            *out.get_mut(w)? = b;
            w += 1;
            code += 1;
            if code == 0xFF {
                *out.get_mut(code_at)? = code;
                code_at = w;
                w += 1;
                code = 1;
            }
        }
    }
    *out.get_mut(code_at)? = code;
    Some(w)
}

/// Decodes a COBS frame (without its delimiter) in place; returns the
/// decoded length, or `None` if the frame is not valid COBS (a 0x00 byte,
/// or a code that runs past the end).
pub fn cobs_decode_in_place(buf: &mut [u8]) -> Option<usize> {
    let (mut r, mut w) = (0, 0);
    while r < buf.len() {
        let code = buf[r] as usize;
        if code == 0 || r + code > buf.len() {
            return None;
        }
        r += 1;
        for _ in 1..code {
            let b = buf[r];
            if b == 0 {
                return None;
            }
            buf[w] = b;
            w += 1;
            r += 1;
        }
        if code != 0xFF && r < buf.len() {
            buf[w] = 0;
            w += 1;
        }
    }
    Some(w)
}

#[cfg(test)]
mod tests {
    use super::*;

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
