//! Fuzzes the board profile parser (boards/*.toml): any text must give a
//! profile or an error naming the file, never a panic; a profile that
//! parses gives its run settings. `cargo fuzz run board --features std`.
#![no_main]

use std::path::Path;

use istnet_edge::board::Board;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let file = Path::new("boards/fuzz.toml");
    match Board::parse(text, file) {
        Ok(board) => {
            board.run_settings();
            assert!(board.estimated_fps().is_finite());
        }
        Err(e) => assert_eq!(e.file, file),
    }
});
