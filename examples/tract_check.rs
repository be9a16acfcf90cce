//! Loads an exported IST-Net graph in tract, runs it on the test vectors
//! beside it (`python -m training.export` and `training.quantize` write
//! both), prints the largest difference from the expected outputs and
//! fails beyond the tolerance of the graph's precision. `--runs N` then
//! runs N more inferences of one object (the vectors' first) and prints
//! their median and mean time: cross/insns.sh counts the instructions of runs under qemu and takes the difference, which leaves
//! instructions per inference without loading and optimisation.
//! `--tract-alone` times the plan tract makes without the crate's kernels
//! (`istnet_edge::model::kernels`), for comparison.
//!
//! `cargo run --release --example tract_check -- target/models/istnet-edge.onnx [--runs N] [--tract-alone]`

use std::path::PathBuf;
use std::time::Instant;

use tract_onnx::prelude::*;

#[path = "../tests/support/vectors.rs"]
mod vectors;

const USAGE: &str =
    "usage: tract_check MODEL.onnx [--runs N] [--tract-alone] (with MODEL.vectors/ beside it)";

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let onnx = PathBuf::from(args.next().ok_or(USAGE)?);
    let (mut runs, mut tract_alone) = (0, false);
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--runs" => {
                let n = args.next().ok_or(USAGE)?;
                runs = n
                    .parse::<usize>()
                    .map_err(|e| format!("--runs {n}: {e}\n{USAGE}"))?;
            }
            "--tract-alone" => tract_alone = true,
            _ => return Err(format!("unknown argument {arg}\n{USAGE}").into()),
        }
    }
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
        let facts = vectors::facts(&one);
        let model = if tract_alone {
            istnet_edge::model::optimise(&onnx, &facts)?
        } else {
            let (model, n) = istnet_edge::model::optimise_with_kernels(&onnx, &facts)?;
            println!("  {n} nodes changed by the crate's kernels");
            model
        };
        let plan = model.into_runnable()?;
        let inputs: TVec<TValue> = one.into_iter().map(TValue::from).collect();
        let mut times = Vec::with_capacity(runs);
        for _ in 0..runs {
            let start = Instant::now();
            plan.run(inputs.clone())?;
            times.push(start.elapsed());
        }
        times.sort();
        let mean = times.iter().sum::<std::time::Duration>() / runs as u32;
        println!(
            "  {runs} more runs of one object: median {:.2?}, mean {mean:.2?} per run",
            times[runs / 2]
        );
    }
    Ok(())
}
