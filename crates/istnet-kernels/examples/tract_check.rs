//! Loads an exported IST-Net graph in tract, runs it on the test vectors
//! beside it (`python -m training.export` and `training.quantize` write
//! both), prints the largest difference from the expected outputs and
//! fails beyond the tolerance of the graph's precision. `--runs N` then
//! runs N more inferences of one object (the vectors' first; `--batch B`:
//! a batch of B copies of it; `--threads 2`: the crate's kernels on two
//! threads, `istnet_kernels::on_two_threads`, or with
//! `--tract-alone` tract's executor a pool of two) and prints their
//! median and mean time: cross/insns.sh counts the instructions of runs
//! under qemu and takes the difference, which leaves instructions per
//! inference without loading and optimisation.
//! `--tract-alone` times the plan tract makes without the crate's kernels
//! (`istnet_kernels`), for comparison. `--profile` then
//! times every node over N more runs and prints, from each node's fastest
//! run, the operators' totals and the slowest nodes (set beside ONNX
//! Runtime's profile of the same graph, `training.profile_onnxruntime`).
//!
//! `cargo run --release --example tract_check -- target/models/istnet-edge.onnx [--runs N] [--batch B] [--threads 1|2] [--tract-alone] [--profile]`

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use istnet_kernels::on_two_threads;
use tract_linalg::multithread::{multithread_tract_scope, Executor};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::plan::{self, SimpleState};

// Shared with the tests and benches: its `in_workspace` is theirs (model
// paths given here are the caller's own).
#[path = "../tests/support/vectors.rs"]
#[allow(dead_code)]
mod vectors;

const USAGE: &str = "usage: tract_check MODEL.onnx [--runs N] [--batch B] [--threads 1|2] [--tract-alone] [--profile] \
     (with MODEL.vectors/ beside it)";

/// Nodes listed by `--profile`.
const SLOWEST: usize = 25;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    istnet_kernels::keep_freed_memory();
    let mut args = std::env::args().skip(1);
    let first = args.next().ok_or(USAGE)?;
    if first == "--help" || first == "-h" {
        println!("{USAGE}");
        return Ok(());
    }
    let onnx = PathBuf::from(first);
    let (mut runs, mut batch, mut threads, mut tract_alone, mut profile) = (0, 1, 1, false, false);
    while let Some(arg) = args.next() {
        match arg.as_str() {
            option @ ("--runs" | "--batch" | "--threads") => {
                let n = args.next().ok_or(USAGE)?;
                let (wanted, allowed): (&str, fn(usize) -> bool) = match option {
                    "--runs" => ("a count", |_| true),
                    "--batch" => ("a count above zero", |n| n > 0),
                    _ => ("1 or 2", |n| n == 1 || n == 2),
                };
                let n = n
                    .parse::<usize>()
                    .ok()
                    .filter(|&n| allowed(n))
                    .ok_or_else(|| format!("{option} {n}: not {wanted}\n{USAGE}"))?;
                match option {
                    "--runs" => runs = n,
                    "--batch" => batch = n,
                    _ => threads = n,
                }
            }
            "--help" | "-h" => {
                println!("{USAGE}");
                return Ok(());
            }
            "--tract-alone" => tract_alone = true,
            "--profile" => profile = true,
            _ => return Err(format!("unknown argument {arg}\n{USAGE}").into()),
        }
    }
    let v = vectors::Vectors::read(&onnx.with_extension("vectors"))?;
    let start = Instant::now();
    let comparison = vectors::compare(&onnx, &v, istnet_kernels::Isa::from_env()?)?;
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
        let batched: Vec<Tensor> = v
            .repeated(batch)?
            .inputs
            .into_iter()
            .map(|n| n.tensor)
            .collect();
        let facts = vectors::facts(&batched);
        let model = if tract_alone {
            istnet_kernels::optimise(&onnx, &facts)?
        } else {
            let isa = istnet_kernels::Isa::from_env()?;
            let (model, n) = istnet_kernels::optimise_with_kernels(&onnx, &facts, isa)?;
            println!("  {n} nodes changed by the kernels at {isa}");
            model
        };
        let plan = model.into_runnable()?;
        let inputs: TVec<TValue> = batched.into_iter().map(TValue::from).collect();
        let timed = || time(&plan, &inputs, runs, batch, profile);
        match (threads, tract_alone) {
            (1, _) => timed()?,
            (_, false) => on_two_threads(timed)?,
            (_, true) => multithread_tract_scope(Executor::multithread(2), timed)?,
        }
    }
    Ok(())
}

/// Runs `plan` `runs` times on `inputs` (`batch` objects) and prints the
/// median and mean time, then, where asked, the `profile`.
fn time(
    plan: &Arc<TypedRunnableModel>,
    inputs: &TVec<TValue>,
    runs: usize,
    batch: usize,
    profile: bool,
) -> TractResult<()> {
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs {
        let start = Instant::now();
        plan.run(inputs.clone())?;
        times.push(start.elapsed());
    }
    times.sort();
    let mean = times.iter().sum::<std::time::Duration>() / runs as u32;
    println!(
        "  {runs} more runs of {batch} object(s): median {:.2?}, mean {mean:.2?} per run",
        times[runs / 2]
    );
    if profile {
        print_profile(plan, inputs, runs)?;
    }
    Ok(())
}

/// Times every node of `plan` over `runs` runs of `inputs` and prints,
/// from each node's fastest run, each operator's total and the slowest
/// nodes.
fn print_profile(
    plan: &Arc<TypedRunnableModel>,
    inputs: &TVec<TValue>,
    runs: usize,
) -> TractResult<()> {
    let model = plan.model();
    let mut best = vec![Duration::MAX; model.nodes.len()];
    let mut state = SimpleState::new(plan)?;
    for _ in 0..runs {
        // Zero for the nodes a run does not evaluate (sources, constants).
        let mut times = vec![Duration::ZERO; model.nodes.len()];
        state.run_plan_with_eval(inputs.clone(), |context, op_state, node, node_inputs| {
            let start = Instant::now();
            let outputs = plan::eval(context, op_state, node, node_inputs);
            times[node.id] = start.elapsed();
            outputs
        })?;
        for (best, time) in best.iter_mut().zip(times) {
            *best = (*best).min(time);
        }
    }
    let mut by_operator: BTreeMap<String, (Duration, usize)> = BTreeMap::new();
    for node in &model.nodes {
        let entry = by_operator.entry(node.op().name().to_string()).or_default();
        entry.0 += best[node.id];
        entry.1 += 1;
    }
    let mut operators: Vec<_> = by_operator.into_iter().collect();
    operators.sort_by_key(|(_, (time, _))| std::cmp::Reverse(*time));
    println!(
        "  per node, fastest of {runs} runs: {:.2?} in all",
        best.iter().sum::<Duration>()
    );
    for (name, (time, nodes)) in &operators {
        println!("  {time:>10.2?} {nodes:>4} x {name}");
    }
    let mut nodes: Vec<_> = model.nodes.iter().collect();
    nodes.sort_by_key(|node| std::cmp::Reverse(best[node.id]));
    println!("  the {SLOWEST} slowest nodes:");
    for node in nodes.into_iter().take(SLOWEST) {
        println!(
            "  {:>10.2?} {} {} [{}]",
            best[node.id],
            node.name,
            node.op().name(),
            node.op().info()?.join("; ")
        );
    }
    Ok(())
}
