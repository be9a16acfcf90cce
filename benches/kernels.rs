//! The crate's kernels (`istnet_edge::model::kernels`) against the tract
//! operators they replace, in the same run, on the size of the largest
//! float-to-uint8 border of the edge graph before the first-layer rewrite
//! (64 channels of 256 centroids x 32 neighbours). Whole graphs with and
//! without them: `cargo bench --bench tract`.
//!
//! `cargo bench --bench kernels`

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use istnet_edge::model::kernels;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::element_wise::ElementWiseMiniOp;
use tract_onnx::tract_core::ops::quant::QuantizeLinearU8;

fn quantize(c: &mut Criterion) {
    let values = 64 * 256 * 32;
    let xs: Vec<f32> = (0..values)
        .map(|i| ((i % 997) as f32 - 498.0) * 0.01)
        .collect();
    let input = Tensor::from_shape(&[values], &xs).expect("tensor");
    let (multiplier, zero_point) = (1.0 / 0.02, 128);
    let ours = kernels::QuantizeU8 {
        multiplier,
        zero_point,
    };
    let tract = QuantizeLinearU8 {
        scale: multiplier,
        zero_point,
    };
    let mut g = c.benchmark_group("quantize_u8");
    g.throughput(Throughput::Elements(values as u64));
    g.bench_function("tract", |b| {
        b.iter(|| tract.eval_out_of_place(&input, None).expect("runs"))
    });
    g.bench_function("istnet", |b| {
        b.iter(|| ours.eval_out_of_place(&input, None).expect("runs"))
    });
    g.finish();
}

criterion_group!(benches, quantize);
criterion_main!(benches);
