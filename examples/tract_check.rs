//! Loads an exported IST-Net graph in tract, runs it on the test vectors
//! beside it (`python -m training.export` and `training.quantize` write
//! both), prints the largest difference from the expected outputs and
//! fails beyond the tolerance of the graph's precision. `--runs N` then
//! runs N more inferences of one object (the vectors' first): cross/insns.sh counts the
//! instructions of runs under qemu and takes the difference, which leaves
//! instructions per inference without loading and optimisation.
//!
//! `cargo run --release --example tract_check -- target/models/istnet-edge.onnx [--runs N]`

use std::path::PathBuf;
use std::time::Instant;

use tract_onnx::prelude::*;

#[path = "../tests/support/vectors.rs"]
mod vectors;

const USAGE: &str = "usage: tract_check MODEL.onnx [--runs N] (with MODEL.vectors/ beside it)";

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (onnx, runs) = match args.as_slice() {
        [model] => (PathBuf::from(model), 0),
        [model, flag, n] if flag == "--runs" => (
            PathBuf::from(model),
            n.parse::<usize>()
                .map_err(|e| format!("--runs {n}: {e}\n{USAGE}"))?,
        ),
        _ => return Err(USAGE.into()),
    };
    let v = vectors::Vectors::read(&onnx.with_extension("vectors"))?;
    let start = Instant::now();
    let comparison = vectors::compare(&onnx, &v)?;
    println!(
        "{} ({}): loaded, optimised and ran in {:.2?}",
        onnx.display(),
        comparison.precision,
        start.elapsed()
    );
    for e in &comparison.outputs {
        println!(
            "  {}: largest difference {:e} (allowed {:e})",
            e.name, e.max, e.allowed
        );
    }
    comparison
        .check()
        .map_err(|e| format!("{}: {e}", onnx.display()))?;
    if runs > 0 {
        let one: Vec<Tensor> = v
            .inputs
            .iter()
            .map(|n| n.tensor.slice(0, 0, 1))
            .collect::<TractResult<_>>()?;
        let plan = vectors::plan(&onnx, &one)?;
        let inputs: TVec<TValue> = one.into_iter().map(TValue::from).collect();
        let start = Instant::now();
        for _ in 0..runs {
            plan.run(inputs.clone())?;
        }
        println!(
            "  {runs} more runs of one object: {:.2?} per run",
            start.elapsed() / runs as u32
        );
    }
    Ok(())
}
