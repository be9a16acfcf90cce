//! Per-object latency of the exported IST-Net graphs in tract, for each
//! model in `ISTNET_MODELS` (default target/models; `python -m
//! training.export` and `training.quantize` write them): float and int8
//! graphs, one and two threads (two: the crate's kernels' halves on
//! their helper thread, `kernels::on_two_threads`), batch 1 and 5, in
//! the crate's plan (`istnet_kernels::plan_for`, with the freed memory
//! kept: `keep_freed_memory`) at the level `ISTNET_ISA` names (default:
//! the best this CPU runs; `cargo bench --bench isa` compares the levels);
//! each also in tract's plan alone, without the crate's kernels
//! (`batch1-tract-alone`, one thread). The peer is ONNX Runtime on the
//! same files and inputs with the same threads:
//! `training/.venv/bin/python -m training.bench_onnxruntime target/models`,
//! run right after this in the same session.
//!
//! `cargo bench --bench tract`

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use istnet_kernels::{on_two_threads, Isa};
use tract_onnx::prelude::*;

#[path = "../tests/support/vectors.rs"]
mod vectors;

fn bench(c: &mut Criterion) {
    istnet_kernels::keep_freed_memory();
    let dir =
        vectors::in_workspace(&std::env::var("ISTNET_MODELS").unwrap_or("target/models".into()));
    let Ok(entries) = std::fs::read_dir(&dir) else {
        eprintln!(
            "no models in {}: run python -m training.export first",
            dir.display()
        );
        return;
    };
    let mut models: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "onnx"))
        .collect();
    models.sort();
    let isa = Isa::from_env().unwrap_or_else(|e| panic!("{e}"));
    for threads in [1usize, 2] {
        let mut g = c.benchmark_group(format!("tract_{threads}thread"));
        g.sample_size(10);
        for onnx in &models {
            let name = onnx
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let v = vectors::Vectors::read(&onnx.with_extension("vectors")).expect("vectors");
            // Time only what computes the right thing.
            vectors::compare(onnx, &v, isa)
                .and_then(|c| c.check())
                .unwrap_or_else(|e| panic!("{name}: {e:?}"));
            for batch in [1usize, 5] {
                let repeated = v.repeated(batch).expect("batch");
                let inputs: Vec<Tensor> = repeated.inputs.into_iter().map(|n| n.tensor).collect();
                let plan = vectors::plan(onnx, &inputs, isa).expect("plan");
                let values: TVec<TValue> = inputs.iter().map(|t| t.clone().into()).collect();
                g.throughput(Throughput::Elements(batch as u64));
                g.bench_function(BenchmarkId::new(&name, format!("batch{batch}")), |b| {
                    if threads == 1 {
                        b.iter(|| plan.run(values.clone()).expect("runs"))
                    } else {
                        b.iter(|| on_two_threads(|| plan.run(values.clone()).expect("runs")))
                    }
                });
                if threads == 1 && batch == 1 {
                    // The peer of the crate's kernels: tract's plan alone.
                    let alone = istnet_kernels::optimise(onnx, &vectors::facts(&inputs))
                        .and_then(|m| m.into_runnable())
                        .expect("plan");
                    g.bench_function(BenchmarkId::new(&name, "batch1-tract-alone"), |b| {
                        b.iter(|| alone.run(values.clone()).expect("runs"))
                    });
                }
            }
        }
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
