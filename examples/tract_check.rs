//! Loads an exported IST-Net graph in tract, runs it on the test vectors
//! beside it (`python -m training.export` writes both) and prints the
//! largest difference from PyTorch per output and the time per run.
//!
//! `cargo run --release --example tract_check -- target/models/istnet-edge.onnx`

use std::path::PathBuf;
use std::time::Instant;

#[path = "../tests/support/vectors.rs"]
mod vectors;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let Some(onnx) = std::env::args().nth(1).map(PathBuf::from) else {
        return Err("usage: tract_check MODEL.onnx (with MODEL.vectors/ beside it)".into());
    };
    let v = vectors::Vectors::read(&onnx.with_extension("vectors"))?;
    let start = Instant::now();
    let errors = vectors::max_errors(&onnx, &v)?;
    println!(
        "{}: loaded, optimised and ran in {:.2?}",
        onnx.display(),
        start.elapsed()
    );
    for (name, err) in errors {
        println!("  {name}: largest difference from PyTorch {err:e}");
    }
    Ok(())
}
