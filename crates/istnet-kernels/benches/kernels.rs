//! The crate's kernels (`istnet_kernels`) against the tract
//! operators they replace, in the same run: quantization on the size of
//! the largest float-to-uint8 border of the edge graph before the
//! first-layer rewrite (64 channels of 256 centroids x 32 neighbours), the
//! max over neighbours on its largest max pool, the ResNet stem's max pool
//! (3x3, stride 2, 32 channels of 48 x 48), the patches of its largest
//! 3x3 convolution (32 channels of 96 x 96) for the int8 dot-product
//! kernels, the centroids' subtraction on its largest grouping (256
//! centroids x 32 neighbours x 16 channels), its largest gather of rows
//! (16 channels of 512 points at 8192 neighbours), its largest interpolation of
//! features (128 channels of 256 points at 3 of them for each of 512),
//! float convolutions of its shapes and the paper graph's, and its last
//! bilinear upsampling. Whole graphs with and
//! without them: `cargo bench --bench tract`.
//!
//! `cargo bench --bench kernels`

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use istnet_kernels as kernels;
use tract_linalg::pack::PackedI8K4;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::array::Gather;
use tract_onnx::tract_core::ops::change_axes::AxisOp;
use tract_onnx::tract_core::ops::cnn::conv::{Conv, Im2Col, KernelFormat};
use tract_onnx::tract_core::ops::cnn::{MaxPool, PaddingSpec, PoolSpec};
use tract_onnx::tract_core::ops::element_wise::ElementWiseMiniOp;
use tract_onnx::tract_core::ops::nn::{DataFormat, Reduce, Reducer};
use tract_onnx::tract_core::ops::quant::QuantizeLinearU8;

/// `model` optimised by tract, as tract runs it and with the one
/// substitute it has.
fn tract_and_ours(model: TypedModel) -> TractResult<(Arc<TypedSimplePlan>, Arc<TypedSimplePlan>)> {
    let tract = model.into_optimized()?;
    let mut ours = tract.clone();
    assert_eq!(kernels::substitute(&mut ours, kernels::Isa::best()), 1);
    Ok((tract.into_runnable()?, ours.into_runnable()?))
}

/// `model` optimised by tract, as tract runs it and with the crate's
/// substitutes on its decluttered form; with how many nodes those changed.
fn decluttered_and_ours(
    model: TypedModel,
) -> TractResult<(usize, Arc<TypedSimplePlan>, Arc<TypedSimplePlan>)> {
    let mut ours = model.clone().into_decluttered()?;
    let changed = kernels::substitute_decluttered(&mut ours, kernels::Isa::best())?;
    let tract = model.into_optimized()?.into_runnable()?;
    Ok((changed, tract, ours.into_optimized()?.into_runnable()?))
}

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
        int8: false,
        isa: kernels::Isa::best(),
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

/// tract's optimised (1, K) max pool as a one-node plan, and the same plan
/// with the substitute, on the edge graph's largest one (32 channels of 256
/// centroids x 32 neighbours), f32 and u8.
fn max_pool(c: &mut Criterion) {
    let (channels, m, k) = (32, 256, 32);
    let mut g = c.benchmark_group("max_over_neighbours");
    g.throughput(Throughput::Elements((channels * m * k) as u64));
    for dt in [DatumType::F32, DatumType::U8] {
        let values: Vec<f32> = (0..channels * m * k)
            .map(|i| ((i * 7919) % 251) as f32)
            .collect();
        let input = Tensor::from_shape(&[1, channels, m, k], &values)
            .and_then(|t| t.cast_to_dt(dt).map(|t| t.into_owned()))
            .expect("input");
        let mut model = TypedModel::default();
        let plans = model
            .add_source("x", dt.fact([1, channels, m, k]))
            .and_then(|x| {
                let pool = kernels::MaxOverLastAxis::tract_pool(channels, k);
                model.wire_node("pool", pool, &[x])
            })
            .and_then(|out| model.select_output_outlets(&out))
            .and_then(|_| tract_and_ours(model))
            .expect("plans");
        let inputs: TVec<TValue> = tvec!(input.into());
        g.bench_function(format!("tract_{dt:?}"), |b| {
            b.iter(|| plans.0.run(inputs.clone()).expect("runs"))
        });
        g.bench_function(format!("istnet_{dt:?}"), |b| {
            b.iter(|| plans.1.run(inputs.clone()).expect("runs"))
        });
    }
    g.finish();
}

/// The ResNet stem's max pool (3x3, stride 2, padding 1) on the edge
/// graph's 32 channels of 48 x 48, tract's against [`kernels::WindowMax`].
fn window_max(c: &mut Criterion) {
    let shape = [1, 32, 48, 48];
    let values: Vec<f32> = (0..shape.iter().product::<usize>())
        .map(|i| ((i * 7919) % 251) as f32 - 125.0)
        .collect();
    let input = Tensor::from_shape(&shape, &values).expect("input");
    let pool = MaxPool {
        pool_spec: PoolSpec {
            data_format: DataFormat::NCHW,
            kernel_shape: tvec![3, 3],
            padding: PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]),
            dilations: None,
            strides: Some(tvec![2, 2]),
            input_channels: 32,
            output_channels: 32,
        },
        with_index_outputs: None,
    };
    let mut model = TypedModel::default();
    let plans = model
        .add_source("x", f32::fact(shape))
        .and_then(|x| model.wire_node("pool", pool, &[x]))
        .and_then(|out| model.select_output_outlets(&out))
        .and_then(|_| tract_and_ours(model))
        .expect("plans");
    let inputs: TVec<TValue> = tvec!(input.into());
    let mut g = c.benchmark_group("window_max");
    g.throughput(Throughput::Elements(values.len() as u64));
    g.bench_function("tract/3x3s2at48x48", |b| {
        b.iter(|| plans.0.run(inputs.clone()).expect("runs"))
    });
    g.bench_function("istnet/3x3s2at48x48", |b| {
        b.iter(|| plans.1.run(inputs.clone()).expect("runs"))
    });
    g.finish();
}

/// tract's `Im2col` into `PackedI8K4` panels as a one-node plan, and the
/// same plan with the substitute, on the patches of the edge graph's
/// largest 3x3 convolution (32 channels of 96 x 96, padding 1), u8 with a
/// zero point: one of this build's kernels with that packing gives the
/// panel width.
fn patches(c: &mut Criterion) {
    let shape = [1, 32, 96, 96];
    let kernel = tract_linalg::mmm_routines::declared()
        .map(|routine| (routine.make)())
        .find_map(|kernel| {
            let packing = kernel
                .packings()
                .iter()
                .position(|(_, b)| b.is::<PackedI8K4>())?;
            Some((kernel, packing))
        });
    let Some((kernel, packing)) = kernel else {
        eprintln!("patches: no PackedI8K4 kernel in this build");
        return;
    };
    let spec = PoolSpec {
        data_format: DataFormat::NCHW,
        kernel_shape: tvec![3, 3],
        padding: PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]),
        dilations: None,
        strides: None,
        input_channels: 32,
        output_channels: 32,
    };
    let full_shape = ShapeFact::from_dims(shape.iter().map(|&d| d.to_dim()));
    let values: Vec<u8> = (0..shape.iter().product::<usize>())
        .map(|i| (i * 37) as u8)
        .collect();
    let input = Tensor::from_shape(&shape, &values).expect("input");
    let mut model = TypedModel::default();
    let plans = Im2Col::new(spec, 1, 32 * 9, &full_shape, kernel, packing)
        .and_then(|im2col| {
            let x = model.add_source("x", u8::fact(shape))?;
            let pad = model.add_const("pad", tensor0(128u8))?;
            model.wire_node("im2col", im2col, &[x, pad])
        })
        .and_then(|out| model.select_output_outlets(&out))
        .and_then(|_| {
            let mut ours = model.clone();
            assert_eq!(kernels::substitute(&mut ours, kernels::Isa::best()), 1);
            Ok((model.into_runnable()?, ours.into_runnable()?))
        })
        .expect("plans");
    let inputs: TVec<TValue> = tvec!(input.into());
    let mut g = c.benchmark_group("patches_k4");
    g.throughput(Throughput::Bytes((32 * 9 * 96 * 96) as u64));
    g.bench_function("tract", |b| {
        b.iter(|| plans.0.run(inputs.clone()).expect("runs"))
    });
    g.bench_function("istnet", |b| {
        b.iter(|| plans.1.run(inputs.clone()).expect("runs"))
    });
    g.finish();
}

/// tract's optimised `Sub` of the grouped points minus their centroid's
/// term (256 x 32 x 16 minus 256 x 1 x 16, f32) as a one-node plan, and
/// the same plan with the substitute.
fn sub_repeated(c: &mut Criterion) {
    let (m, k, channels) = (256, 32, 16);
    let values =
        |n: usize| -> Vec<f32> { (0..n).map(|i| ((i * 7919) % 251) as f32 * 0.1).collect() };
    let a = Tensor::from_shape(&[m, k, channels], &values(m * k * channels)).expect("a");
    let b = Tensor::from_shape(&[m, 1, channels], &values(m * channels)).expect("b");
    let mut model = TypedModel::default();
    let plans = model
        .add_source("a", f32::fact([m, k, channels]))
        .and_then(|a| Ok((a, model.add_source("b", f32::fact([m, 1, channels]))?)))
        .and_then(|(a, b)| {
            model.wire_node("sub", tract_onnx::tract_core::ops::math::sub(), &[a, b])
        })
        .and_then(|out| model.select_output_outlets(&out))
        .and_then(|_| tract_and_ours(model))
        .expect("plans");
    let inputs: TVec<TValue> = tvec!(a.into(), b.into());
    let mut g = c.benchmark_group("sub_repeated");
    g.throughput(Throughput::Elements((m * k * channels) as u64));
    g.bench_function("tract", |b| {
        b.iter(|| plans.0.run(inputs.clone()).expect("runs"))
    });
    g.bench_function("istnet", |b| {
        b.iter(|| plans.1.run(inputs.clone()).expect("runs"))
    });
    g.finish();
}

/// tract's `Gather` of the grouping's rows (16 channels of 512 points
/// at 8192 neighbours, the edge graph's largest) as a one-node plan, and
/// the same plan with [`kernels::RowGather`].
fn row_gather(c: &mut Criterion) {
    let (m, channels, n) = (512, 16, 8192);
    let data: Vec<f32> = (0..m * channels).map(|i| (i % 97) as f32 * 0.1).collect();
    let at: Vec<i64> = (0..n).map(|i| ((i * 7919) % m) as i64).collect();
    let mut model = TypedModel::default();
    let plans = model
        .add_source("data", f32::fact([m, channels]))
        .and_then(|x| Ok((x, model.add_source("indices", i64::fact([n]))?)))
        .and_then(|(x, at)| model.wire_node("gather", Gather::new(0), &[x, at]))
        .and_then(|out| model.select_output_outlets(&out))
        .and_then(|_| tract_and_ours(model))
        .expect("plans");
    let inputs: TVec<TValue> = tvec!(
        Tensor::from_shape(&[m, channels], &data)
            .expect("data")
            .into(),
        Tensor::from_shape(&[n], &at).expect("indices").into()
    );
    let mut g = c.benchmark_group("row_gather");
    g.throughput(Throughput::Elements((n * channels) as u64));
    g.bench_function("tract", |b| {
        b.iter(|| plans.0.run(inputs.clone()).expect("runs"))
    });
    g.bench_function("istnet", |b| {
        b.iter(|| plans.1.run(inputs.clone()).expect("runs"))
    });
    g.finish();
}

/// tract's `Gather` of feature rows, product with the weights and sum
/// over the three neighbours (the edge graph's largest feature
/// propagation: 128 channels of 256 points for each of 512), as tract
/// optimises the decluttered model and with [`kernels::WeightedGather`].
fn weighted_gather(c: &mut Criterion) {
    let (m, channels, n, k) = (256, 128, 512, 3);
    let data: Vec<f32> = (0..m * channels).map(|i| (i % 97) as f32 * 0.1).collect();
    let at: Vec<i64> = (0..n * k).map(|i| ((i * 7919) % m) as i64).collect();
    let weights: Vec<f32> = (0..n * k).map(|i| (i % 3) as f32 * 0.25).collect();
    let mut model = TypedModel::default();
    let plans = model
        .add_source("data", f32::fact([1, m, channels]))
        .and_then(|x| Ok((x, model.add_source("indices", i64::fact([n * k]))?)))
        .and_then(|(x, at)| model.wire_node("gather", Gather::new(1), &[x, at]))
        .and_then(|rows| {
            let split = AxisOp::Reshape(1, tvec![(n * k).to_dim()], tvec![n.to_dim(), k.to_dim()]);
            model.wire_node("split", split, &rows)
        })
        .and_then(|rows| Ok((rows, model.add_source("weights", f32::fact([1, n, k, 1]))?)))
        .and_then(|(rows, w)| {
            model.wire_node(
                "product",
                tract_onnx::tract_core::ops::math::mul(),
                &[rows[0], w],
            )
        })
        .and_then(|p| model.wire_node("sum", Reduce::new(tvec![2], Reducer::Sum), &p))
        .and_then(|out| model.select_output_outlets(&out))
        .and_then(|_| decluttered_and_ours(model))
        .expect("plans");
    assert_eq!(plans.0, 1, "the interpolation replaced");
    let inputs: TVec<TValue> = tvec!(
        Tensor::from_shape(&[1, m, channels], &data)
            .expect("data")
            .into(),
        Tensor::from_shape(&[n * k], &at).expect("indices").into(),
        Tensor::from_shape(&[1, n, k, 1], &weights)
            .expect("weights")
            .into()
    );
    let mut g = c.benchmark_group("weighted_gather");
    g.throughput(Throughput::Elements((n * k * channels) as u64));
    g.bench_function("tract", |b| {
        b.iter(|| plans.1.run(inputs.clone()).expect("runs"))
    });
    g.bench_function("istnet", |b| {
        b.iter(|| plans.2.run(inputs.clone()).expect("runs"))
    });
    g.finish();
}

/// tract's float convolutions of stride 1 (3x3 keeping the size, 1x1)
/// and the ResNet stem's (7x7, stride 2, by its windows) as one-node plans, and the same models with [`kernels::DirectConv`] in
/// their place, on the edge graph's shapes: the last upsampling block (32
/// to 32 channels at 96 x 96), the first (128 to 64 at 24 x 24), layer1
/// (32 at 24 x 24), layer4 (128 at 12 x 12, dilation 4), layer3 (96 at
/// 12 x 12, dilation 2), the last 1x1 (32
/// to 64 at 96 x 96), a grouping's second 1x1 (32 to 64 on 128 centroids
/// x 32 neighbours), the pose estimator's 1x1 (256 to 256 on 512 points);
/// two of the paper graph's: its last upsampling block (64 to 64 at
/// 192 x 192) and layer4 (512 at 24 x 24, dilation 4); and the edge
/// graph's stem (3 to 32 channels, 96 x 96 to 48 x 48).
fn direct_conv(c: &mut Criterion) {
    // (side, channels in, channels out, [height, width], dilation, stride)
    let cases = [
        (3, 32, 32, [96, 96], 1, 1),
        (3, 128, 64, [24, 24], 1, 1),
        (3, 32, 32, [24, 24], 1, 1),
        (3, 128, 128, [12, 12], 4, 1),
        (3, 96, 96, [12, 12], 2, 1),
        (1, 32, 64, [96, 96], 1, 1),
        (1, 32, 64, [128, 32], 1, 1),
        (1, 256, 256, [512, 1], 1, 1),
        (3, 64, 64, [192, 192], 1, 1),
        (3, 512, 512, [24, 24], 4, 1),
        // The ResNet stem: 7x7, stride 2, padding 3, on the RGB crop.
        (7, 3, 32, [96, 96], 1, 2),
    ];
    let mut g = c.benchmark_group("direct_conv");
    for (side, channels_in, channels_out, [height, width], dilation, stride) in cases {
        let pad = side / 2 * dilation;
        let spec = PoolSpec {
            data_format: DataFormat::NCHW,
            kernel_shape: tvec![side, side],
            padding: PaddingSpec::Explicit(tvec![pad; 2], tvec![pad; 2]),
            dilations: Some(tvec![dilation; 2]),
            strides: Some(tvec![stride; 2]),
            input_channels: channels_in,
            output_channels: channels_out,
        };
        let conv = Conv {
            pool_spec: spec,
            kernel_fmt: KernelFormat::OIHW,
            group: 1,
            q_params: None,
        };
        let values =
            |n: usize| -> Vec<f32> { (0..n).map(|i| ((i * 7919) % 251) as f32 * 0.01).collect() };
        let shape = [1, channels_in, height, width];
        let input =
            Tensor::from_shape(&shape, &values(channels_in * height * width)).expect("input");
        let weights = Tensor::from_shape(
            &[channels_out, channels_in, side, side],
            &values(channels_out * channels_in * side * side),
        )
        .expect("weights");
        let bias = Tensor::from_shape(&[channels_out], &values(channels_out)).expect("bias");
        let mut model = TypedModel::default();
        let plans = model
            .add_source("x", f32::fact(shape))
            .and_then(|x| {
                let w = model.add_const("w", weights)?;
                let b = model.add_const("b", bias)?;
                model.wire_node("conv", conv, &[x, w, b])
            })
            .and_then(|out| model.select_output_outlets(&out))
            .and_then(|_| decluttered_and_ours(model))
            .expect("plans");
        if plans.0 == 0 {
            eprintln!(
                "direct_conv: this CPU has no tile for DirectConv (x86-64 with AVX2 and FMA)"
            );
            return;
        }
        let inputs: TVec<TValue> = tvec!(input.into());
        let strided = if stride > 1 {
            format!("s{stride}")
        } else {
            String::new()
        };
        let name = format!(
            "{side}x{side}{strided}/{channels_in}to{channels_out}at{height}x{width}d{dilation}"
        );
        g.throughput(Throughput::Elements(
            (2 * channels_in * channels_out * side * side * height * width / (stride * stride))
                as u64,
        ));
        g.bench_function(format!("tract/{name}"), |b| {
            b.iter(|| plans.1.run(inputs.clone()).expect("runs"))
        });
        g.bench_function(format!("istnet/{name}"), |b| {
            b.iter(|| plans.2.run(inputs.clone()).expect("runs"))
        });
    }
    g.finish();
}

/// The x2 bilinear upsampling (corners aligned) of the edge graph's last
/// block, 32 channels of 48 x 48, as the export computes it: the
/// interpolation matrices' two products, tract's dense ones against
/// [`kernels::SparseProduct`].
fn sparse_product(c: &mut Criterion) {
    let (channels, side) = (32, 48);
    // (2·side, side): PyTorch's source coordinates with corners aligned.
    let matrix = |transposed: bool| {
        let (n_in, n_out) = (side, 2 * side);
        let mut a = vec![0.0f32; n_in * n_out];
        for o in 0..n_out {
            let source = o as f32 * (n_in - 1) as f32 / (n_out - 1) as f32;
            let low = (source.floor() as usize).min(n_in - 1);
            let high = (low + 1).min(n_in - 1);
            let frac = source - low as f32;
            let at = |i: usize| {
                if transposed {
                    i * n_out + o
                } else {
                    o * n_in + i
                }
            };
            a[at(low)] += 1.0 - frac;
            a[at(high)] += frac;
        }
        let shape = if transposed {
            [n_in, n_out]
        } else {
            [n_out, n_in]
        };
        Tensor::from_shape(&shape, &a).expect("matrix")
    };
    let shape = [channels, side, side];
    let xs: Vec<f32> = (0..channels * side * side)
        .map(|i| ((i * 7919) % 251) as f32 * 0.01)
        .collect();
    let input = Tensor::from_shape(&shape, &xs).expect("input");
    let mut model = TypedModel::default();
    let plans = model
        .add_source("x", f32::fact(shape))
        .and_then(|x| {
            let rows = model.add_const("a_h", matrix(false))?;
            let columns = model.add_const("a_w_t", matrix(true))?;
            let product = |axes: &str| -> TractResult<_> {
                Ok(tract_onnx::tract_core::ops::einsum::EinSum::new(
                    axes.parse()?,
                    f32::datum_type(),
                ))
            };
            let y = model.wire_node("rows", product("mk,bkn->bmn")?, &[rows, x])?;
            model.wire_node("columns", product("bmk,kn->bmn")?, &[y[0], columns])
        })
        .and_then(|out| model.select_output_outlets(&out))
        .and_then(|_| decluttered_and_ours(model))
        .expect("plans");
    if plans.0 != 2 {
        eprintln!("sparse_product: SparseProduct runs on x86-64 with AVX2 and FMA only");
        return;
    }
    let inputs: TVec<TValue> = tvec!(input.into());
    let mut g = c.benchmark_group("sparse_product");
    g.throughput(Throughput::Elements((channels * 4 * side * side) as u64));
    g.bench_function("tract/upsample32x48x48", |b| {
        b.iter(|| plans.1.run(inputs.clone()).expect("runs"))
    });
    g.bench_function("istnet/upsample32x48x48", |b| {
        b.iter(|| plans.2.run(inputs.clone()).expect("runs"))
    });
    g.finish();
}

criterion_group!(
    benches,
    quantize,
    max_pool,
    window_max,
    patches,
    sub_repeated,
    row_gather,
    weighted_gather,
    direct_conv,
    sparse_product
);
criterion_main!(benches);
