//! Fuzzes the evaluation's results parsers (JSON lines against an 8-frame
//! recording, and the combined list): any text must give images or an
//! error, never a panic, and whatever parses must evaluate without panic
//! in every IoU mode. `cargo fuzz run eval_results --features std`.
#![no_main]

use istnet_edge::eval::{evaluate, input, Grids, Image, IouMode};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let grids = Grids::published();
    let mut images = vec![Image::default(); 8];
    if input::attach_results(&mut images, text, "fuzz").is_ok() {
        for mode in IouMode::ALL {
            evaluate(&images, mode, &grids);
        }
    }
    if let Ok(loaded) = input::parse_combined(text, "fuzz") {
        for mode in IouMode::ALL {
            evaluate(&loaded.images, mode, &grids);
        }
    }
});
