//! Fuzzes the serial decoder (the no_std `istnet-protocol` crate): any byte stream must decode
//! without panicking, and every message it accepts must re-encode to a
//! frame that decodes to the same message.
#![no_main]

use istnet_protocol::{encode, Decoder, Message, MAX_FRAME};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut decoder = Decoder::new();
    for &b in data {
        if let Some(Ok(message)) = decoder.push(b) {
            if matches!(message, Message::Unknown { .. }) {
                continue;
            }
            let mut frame = [0u8; MAX_FRAME];
            let n = encode(&message, &mut frame).expect("accepted messages re-encode");
            let mut again = Decoder::new();
            let back = frame[..n].iter().find_map(|&b| again.push(b));
            assert_eq!(back, Some(Ok(message)));
        }
    }
});
