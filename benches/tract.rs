//! Per-object latency of the exported IST-Net graphs in tract, for each
//! model in `ISTNET_MODELS` (default target/models; `python -m
//! training.export` and `training.quantize` write them): float and int8
//! graphs, one and two threads (two: the crate's kernels' halves on
//! their helper thread, `kernels::on_two_threads`), batch 1 and 5, in
//! the crate's plan (`istnet_edge::model::plan`, with the freed memory
//! kept: `model::keep_freed_memory`);
//! each also in tract's plan alone, without the crate's kernels
//! (`batch1-tract-alone`, one thread). The peer is ONNX Runtime on the
//! same files and inputs with the same threads:
//! `training/.venv/bin/python -m training.bench_onnxruntime target/models`,
//! run right after this in the same session.
//!
//! `cargo bench --bench tract`

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use istnet_edge::model::kernels::on_two_threads;
use tract_onnx::prelude::*;

#[path = "../tests/support/vectors.rs"]
mod vectors;

fn bench(c: &mut Criterion) {
    istnet_edge::model::keep_freed_memory();
    let dir = PathBuf::from(std::env::var("ISTNET_MODELS").unwrap_or("target/models".into()));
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
            vectors::compare(onnx, &v)
                .and_then(|c| c.check())
                .unwrap_or_else(|e| panic!("{name}: {e:?}"));
            for batch in [1usize, 5] {
                let repeated = v.repeated(batch).expect("batch");
                let inputs: Vec<Tensor> = repeated.inputs.into_iter().map(|n| n.tensor).collect();
                let plan = vectors::plan(onnx, &inputs).expect("plan");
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
                    let alone = istnet_edge::model::optimise(onnx, &vectors::facts(&inputs))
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
