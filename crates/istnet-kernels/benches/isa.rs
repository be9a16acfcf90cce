//! Per-object time of the shipped edge graph (models/istnet-edge.onnx, or
//! the graph `ISTNET_BENCH_GRAPH` names) at every instruction-set level
//! this CPU runs, as a CPU of that level would run it: the kernels at the
//! level (`ISTNET_ISA`) and tract's own kernels cut to it
//! (`TRACT_CPU_ISA`, `Level::tract_cpu_isa`). tract reads its setting
//! once per process, so each level runs in a child process of this one;
//! the rounds are interleaved (each round runs every level in turn), so
//! the machine's drift falls on all of them alike. One thread, batch 1.
//! Reports each level's median and its ratio to the best level's.
//!
//! `cargo bench --bench isa`

use std::process::Command;
use std::time::Instant;

use istnet_kernels::{keep_freed_memory, Isa, ISTNET_ISA};
use tract_onnx::prelude::*;

#[path = "../tests/support/vectors.rs"]
#[allow(dead_code)]
mod vectors;

const ROUNDS: usize = 9;
const RUNS_PER_ROUND: usize = 20;
/// The argument a child runs with.
const CHILD: &str = "--time-one-level";

fn main() -> TractResult<()> {
    let graph = std::env::var("ISTNET_BENCH_GRAPH").unwrap_or("models/istnet-edge.onnx".into());
    let onnx = vectors::in_workspace(&graph);
    if std::env::args().any(|a| a == CHILD) {
        let ms = time_one_level(&onnx)?;
        println!("{ms}");
        return Ok(());
    }
    let levels = Isa::supported();
    let exe = std::env::current_exe()?;
    let mut times = vec![vec![]; levels.len()];
    for _ in 0..ROUNDS {
        for (isa, times) in levels.iter().zip(&mut times) {
            let out = Command::new(&exe)
                .arg(CHILD)
                .env(ISTNET_ISA, isa.level().name())
                .env("TRACT_CPU_ISA", isa.level().tract_cpu_isa())
                .env("ISTNET_BENCH_GRAPH", &onnx)
                .output()?;
            let text = String::from_utf8_lossy(&out.stdout);
            let ms: f64 = text.trim().parse().map_err(|_| {
                anyhow::anyhow!(
                    "the child at {isa} gave {text:?}: {}",
                    String::from_utf8_lossy(&out.stderr)
                )
            })?;
            times.push(ms);
        }
    }
    let median = |t: &mut Vec<f64>| {
        t.sort_by(f64::total_cmp);
        t[t.len() / 2]
    };
    let medians: Vec<f64> = times.iter_mut().map(median).collect();
    let best = medians.last().copied().unwrap_or(f64::NAN);
    println!(
        "{}: batch 1, one thread, {ROUNDS} interleaved rounds of {RUNS_PER_ROUND} runs",
        onnx.display()
    );
    println!("| level | TRACT_CPU_ISA | median ms per object | x best level |");
    println!("|---|---|---|---|");
    for (isa, m) in levels.iter().zip(&medians) {
        let tract = isa.level().tract_cpu_isa();
        println!("| {isa} | `{tract}` | {m:.2} | {:.2} |", m / best);
    }
    Ok(())
}

/// The mean time per run of `onnx`'s plan at the level the environment
/// names, in ms, after checking its outputs against the vectors.
fn time_one_level(onnx: &std::path::Path) -> TractResult<f64> {
    keep_freed_memory();
    let isa = Isa::from_env()?;
    let v = vectors::Vectors::read(&onnx.with_extension("vectors"))?.repeated(1)?;
    vectors::compare(onnx, &v, isa)?.check()?;
    let inputs: Vec<Tensor> = v.inputs.iter().map(|n| n.tensor.clone()).collect();
    let values: TVec<TValue> = inputs.iter().map(|t| t.clone().into()).collect();
    let plan = vectors::plan(onnx, &inputs, isa)?;
    for _ in 0..3 {
        plan.run(values.clone())?;
    }
    let start = Instant::now();
    for _ in 0..RUNS_PER_ROUND {
        plan.run(values.clone())?;
    }
    Ok(start.elapsed().as_secs_f64() * 1e3 / RUNS_PER_ROUND as f64)
}
