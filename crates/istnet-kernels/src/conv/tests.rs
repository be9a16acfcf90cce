use super::*;
use crate::substitute_decluttered;
use crate::testing::{against_tract, assert_close, values};
use tract_onnx::tract_core::ops::cnn::PoolSpec;

/// tract's convolution: a one-node model of `Conv` with constant
/// weights and bias, and its input.
fn tract_conv(
    data_format: DataFormat,
    input: &[usize],
    channels_out: usize,
    kernel: usize,
    stride: usize,
    padding: PaddingSpec,
    dilation: usize,
) -> TractResult<(TypedModel, Tensor)> {
    let channels_in = input[input.len() - 3];
    let spec = PoolSpec::new(
        data_format,
        tvec![kernel, kernel],
        padding,
        Some(tvec![dilation, dilation]),
        Some(tvec![stride, stride]),
        channels_in,
        channels_out,
    );
    let mut model = TypedModel::default();
    let x = model.add_source("x", f32::fact(input))?;
    let y = wire_conv(&mut model, "conv", x, spec, 1)?;
    model.select_output_outlets(&[y])?;
    let x = Tensor::from_shape(input, &values(input.iter().product(), 3))?;
    Ok((model, x))
}

/// tract's convolution of `spec` (OIHW, one group) on `x`, its
/// weights and bias constants from `seed` and the one after.
fn wire_conv(
    model: &mut TypedModel,
    name: &str,
    x: OutletId,
    spec: PoolSpec,
    seed: usize,
) -> TractResult<OutletId> {
    let (channels_in, channels_out) = (spec.input_channels, spec.output_channels);
    let kernel: TVec<usize> = spec.kernel_shape.clone();
    let taps: usize = kernel.iter().product();
    let conv = Conv {
        pool_spec: spec,
        kernel_fmt: KernelFormat::OIHW,
        group: 1,
        q_params: None,
    };
    let shape: TVec<usize> = [channels_out, channels_in]
        .into_iter()
        .chain(kernel)
        .collect();
    let weights = Tensor::from_shape(&shape, &values(channels_out * channels_in * taps, seed))?;
    let bias = Tensor::from_shape(&[channels_out], &values(channels_out, seed + 1))?;
    let w = model.add_const(format!("{name}.w"), weights)?;
    let b = model.add_const(format!("{name}.b"), bias)?;
    Ok(model.wire_node(name, conv, &[x, w, b])?[0])
}

/// tract's own strided convolutions against each tile by their
/// windows: the stem's 7x7 with stride 2 and padding 3, 3x3 with
/// "same" (more padding after than before) and no padding, batched
/// and one image, odd sizes, and more output positions than a span
/// (the second span starting within a row); refused with more input
/// channels than [`PATCHES_CHANNELS`] or a dilation.
#[test]
fn matches_tract_strided_conv() -> TractResult<()> {
    let explicit = |p: usize| PaddingSpec::Explicit(tvec![p, p], tvec![p, p]);
    let cases = [
        (
            DataFormat::NCHW,
            &[1, 3, 20, 22][..],
            9,
            7,
            explicit(3),
            1,
            true,
        ),
        (
            DataFormat::NCHW,
            &[2, 3, 13, 9],
            8,
            3,
            PaddingSpec::SameUpper,
            1,
            true,
        ),
        (
            DataFormat::CHW,
            &[4, 12, 17],
            5,
            3,
            PaddingSpec::Valid,
            1,
            true,
        ),
        (
            DataFormat::NCHW,
            &[1, 3, 70, 40],
            16,
            7,
            explicit(3),
            1,
            true,
        ),
        (
            DataFormat::NCHW,
            &[1, 5, 20, 22],
            8,
            3,
            explicit(1),
            1,
            false,
        ),
        (
            DataFormat::NCHW,
            &[1, 3, 20, 22],
            8,
            3,
            explicit(2),
            2,
            false,
        ),
    ];
    for (format, shape, channels_out, kernel, padding, dilation, replaced) in cases {
        let case = format!("{shape:?} to {channels_out}, {kernel}x{kernel}, {padding:?}");
        let (model, x) = tract_conv(format, shape, channels_out, kernel, 2, padding, dilation)?;
        let node = &model.nodes()[3];
        let conv = node.op_as::<Conv>().context("a Conv")?;
        let ours = DirectConv::replacing_conv(&model, node, conv, Isa::best());
        assert_eq!(ours.is_some(), replaced, "{case}");
        if let Some(ours) = ours {
            matches_every_tile(&ours, model, &x, &case)?;
        }
    }
    Ok(())
}

/// `ours` on `x` by every tile this CPU has against tract's optimised
/// `model` (one input).
fn matches_every_tile(
    ours: &DirectConv,
    model: TypedModel,
    x: &Tensor,
    case: &str,
) -> TractResult<()> {
    let tract = model.into_optimized()?.into_runnable()?;
    let expected = tract.run(tvec![x.clone().into_tvalue()])?;
    for kernel in tile_kernels(Isa::best()) {
        let tile = kernel.tile;
        let got = ours.run_on(&[x], kernel)?;
        assert_close(&got, &expected[0], 1e-4, &format!("{case}, tile {tile}"))?;
    }
    Ok(())
}

/// tract's own convolution (optimised, its im2col product) against
/// each tile on sizes that are no multiple of the tiles or blocks,
/// every dilation of the RGB extractor (4 by phases where the image
/// is multiples of 4, with tiles within and across rows of phases'
/// positions), batched and one image,
/// explicit and "same" padding, input channels in one, two and three
/// chunks.
#[test]
fn matches_tract_conv() -> TractResult<()> {
    let cases: &[(DataFormat, &[usize], usize, usize)] = &[
        (DataFormat::NCHW, &[1, 3, 5, 7], 4, 1),
        (DataFormat::NCHW, &[1, 5, 12, 12], 6, 2),
        (DataFormat::NCHW, &[1, 8, 12, 12], 8, 4),
        (DataFormat::NCHW, &[2, 7, 9, 13], 3, 1),
        (DataFormat::CHW, &[4, 17, 19], 9, 1),
        (DataFormat::NCHW, &[1, 2, 1, 1], 5, 1),
        (DataFormat::NCHW, &[1, 16, 24, 24], 16, 1),
        (DataFormat::NCHW, &[1, 70, 6, 7], 9, 2),
        (DataFormat::NCHW, &[2, 130, 5, 5], 8, 1),
        (DataFormat::NCHW, &[1, 20, 24, 24], 9, 4),
        (DataFormat::NCHW, &[2, 6, 16, 20], 8, 4),
        (DataFormat::CHW, &[3, 8, 4], 5, 4),
    ];
    for &(format, shape, channels_out, dilation) in cases {
        for padding in [
            PaddingSpec::Explicit(tvec![dilation; 2], tvec![dilation; 2]),
            PaddingSpec::SameUpper,
        ] {
            let case = format!("{shape:?} to {channels_out}, dilation {dilation}, {padding:?}");
            let (model, x) = tract_conv(format, shape, channels_out, 3, 1, padding, dilation)?;
            let node = &model.nodes()[3];
            let conv = node.op_as::<Conv>().context("a Conv")?;
            let ours = DirectConv::replacing_conv(&model, node, conv, Isa::best())
                .context(case.clone())?;
            matches_every_tile(&ours, model.clone(), &x, &case)?;
            // Bands of one tile and of a few (most ending within a row).
            for band in [1, 20_000] {
                let banded = DirectConv {
                    band,
                    ..ours.clone()
                };
                matches_every_tile(&banded, model.clone(), &x, &format!("{case}, band {band}"))?;
            }
        }
    }
    Ok(())
}
/// Hand-derived masks: a 3x3 kernel, dilation 2, 4 rows of 5 (20
/// positions in tiles of 8 against 28 with padded rows: masked), eight
/// positions from 3 (columns 3 4 0 1 2 3 4 0): the left taps read
/// nothing in columns 0 and 1, the right ones nothing in 3 and 4; with
/// dilation 1 the padded rows (24 positions either way) and no masks;
/// a 1x1 convolution of 10 positions, tiles of 8: the second tile's
/// first two lanes only.
#[test]
fn masks_edge_columns_and_the_end() {
    let geometry = Geometry::new(4, 5, 3, 2, 8);
    assert_eq!(geometry.row, 5);
    assert_eq!(geometry.columns(3, 8), [0b0111_0011, 0xff, 0b1001_1100]);
    let padded = Geometry::new(4, 5, 3, 1, 8);
    assert_eq!(padded.row, 6);
    assert_eq!(padded.columns(3, 8), [u64::MAX; 3]);
    let row = Geometry::new(1, 10, 1, 0, 8);
    assert_eq!(row.columns(0, 8), [u64::MAX; 3]);
    assert_eq!(row.columns(8, 8), [0b11; 3]);
}

/// 12 x 12, dilation 4, tiles of two rows: the top row of taps reads
/// the image from the fifth row, the bottom one up to the eighth; a
/// tile of the last row and the tail past it skips the bottom row.
#[test]
fn skips_rows_of_taps_outside_the_image() {
    let geometry = Geometry::new(12, 12, 3, 4, 24);
    assert_eq!(geometry.row, 12);
    assert_eq!(geometry.taps_of(0, 24), 3..9);
    assert_eq!(geometry.taps_of(24, 24), 3..9);
    assert_eq!(geometry.taps_of(36, 24), 0..9);
    assert_eq!(geometry.taps_of(84, 24), 0..9);
    assert_eq!(geometry.taps_of(96, 24), 0..6);
    assert_eq!(geometry.taps_of(132, 24), 0..6);
    let small = Geometry::new(3, 12, 3, 4, 24);
    assert_eq!(small.taps_of(0, 24), 3..6);
    assert_eq!(Geometry::new(1, 10, 1, 0, 8).taps_of(8, 8), 0..1);
}

/// Hand-derived row masks: 4 rows of 5, dilation 2, eight positions
/// from 3 (rows 0 0 1 1 1 1 1 2): the top taps read the image in row
/// 2 only, the bottom ones in rows 0 and 1; a 1x1 convolution's all.
#[test]
fn masks_rows_outside_the_image() {
    let geometry = Geometry::new(4, 5, 3, 2, 8);
    assert_eq!(geometry.rows(3, 8), [0b1000_0000, 0xff, 0b0111_1111]);
    assert_eq!(Geometry::new(1, 10, 1, 0, 8).rows(0, 8), [u64::MAX; 3]);
}

/// Hand-derived phases: 8 x 12, dilation 4, is 2 x 3 positions of 16
/// phases, each tap one position of phases away (16 values); the left
/// taps read nothing for the first column of positions, the right
/// ones for the last, each a whole vector; the plane holds a row of
/// zero positions and one zero position, then pixel (4·Y + a, 4·X + b)
/// at position (Y, X), phase 4·a + b, then zeros.
#[test]
fn lays_out_phases() {
    let geometry = Geometry::phases(8, 12, 48);
    assert_eq!(
        (geometry.width, geometry.height, geometry.positions),
        (3, 2, 96)
    );
    assert_eq!(geometry.offsets(), [0, 16, 32, 48, 64, 80, 96, 112, 128]);
    let [left, centre, right] = geometry.columns(0, 48);
    assert_eq!(
        (left, centre, right),
        (0xffff_ffff_0000, 0xffff_ffff_ffff, 0xffff_ffff)
    );
    assert_eq!(
        geometry.rows(48, 48),
        [0xffff_ffff_ffff, 0xffff_ffff_ffff, 0]
    );
    let pixels: Vec<f32> = (0..96).map(|i| i as f32).collect();
    let mut plane = vec![f32::NAN; geometry.plane];
    geometry.fill(&mut plane, &pixels);
    let first = 4 * 16;
    assert!(plane[..first]
        .iter()
        .chain(&plane[first + 96..])
        .all(|&v| v == 0.0));
    for (y, x) in (0..8).flat_map(|y| (0..12).map(move |x| (y, x))) {
        let at = first + (y / 4 * 3 + x / 4) * 16 + y % 4 * 4 + x % 4;
        assert_eq!(plane[at], (y * 12 + x) as f32, "pixel ({y}, {x})");
    }
}

/// Hand-derived: one channel of ones, weights of ones, bias 0.5: each
/// output is 0.5 plus the number of its neighbours inside the image
/// (itself included): 4 at the corners, 6 on the edges, 9 inside.
#[test]
fn counts_neighbours() -> TractResult<()> {
    let op = DirectConv::new(
        3,
        1,
        &[1.0; 9],
        &[0.5],
        (1, 1),
        Layout::Images { batched: false },
        Isa::best(),
    )?;
    let x = Tensor::from_shape(&[1, 3, 4], &[1.0f32; 12])?;
    let expected = [4.5, 6.5, 6.5, 4.5, 6.5, 9.5, 9.5, 6.5, 4.5, 6.5, 6.5, 4.5];
    for kernel in tile_kernels(Isa::best()) {
        let y = op.run_on(&[&x], kernel)?;
        assert_eq!(y.shape(), &[1, 3, 4]);
        assert_eq!(y.try_as_plain_ram()?.as_slice::<f32>()?, &expected);
    }
    Ok(())
}

/// Inputs of the wrong rank, channel count or length are refused with
/// their shape named.
#[test]
fn refuses_other_inputs() -> TractResult<()> {
    let op = DirectConv::new(
        3,
        1,
        &[1.0; 18],
        &[0.0],
        (1, 2),
        Layout::Images { batched: true },
        Isa::best(),
    )?;
    for shape in [&[1, 3, 4, 4][..], &[2, 4, 4]] {
        let x = Tensor::zero::<f32>(shape)?;
        let error = op.run(&x).err().context("refused")?.to_string();
        assert!(error.contains(&format!("{shape:?}")), "{error}");
    }
    let rows = Layout::Channels {
        images: 1,
        output_shape: tvec![1, 5],
        input_channels_last: false,
        output_channels_last: false,
    };
    let op = DirectConv::new(1, 0, &[1.0; 2], &[0.0], (1, 2), rows, Isa::best())?;
    for shape in [&[3, 5][..], &[2, 4]] {
        let x = Tensor::zero::<f32>(shape)?;
        let error = op.run(&x).err().context("refused")?.to_string();
        assert!(error.contains(&format!("{shape:?}")), "{error}");
    }
    let images = Layout::Images { batched: true };
    assert!(DirectConv::new(
        3,
        1,
        &[1.0; 17],
        &[0.0],
        (1, 2),
        images.clone(),
        Isa::best()
    )
    .is_err());
    assert!(DirectConv::new(1, 1, &[1.0; 2], &[0.0], (1, 2), images, Isa::best()).is_err());
    Ok(())
}

/// Only 3x3 convolutions of stride 1 that keep the size, and 1x1 ones
/// (the products tract's declutter makes of them, after its
/// downsampling for a stride), are replaced, and the model's values
/// stay tract's.
#[test]
fn replaces_only_what_it_computes() -> TractResult<()> {
    let same = |d: usize| PaddingSpec::Explicit(tvec![d, d], tvec![d, d]);
    let cases = [
        (3, 1, same(1), 1, true),
        (3, 1, same(2), 2, true),
        // Four channels: by its windows.
        (3, 2, same(1), 1, true),
        (1, 1, PaddingSpec::Valid, 1, true),
        (1, 2, PaddingSpec::Valid, 1, true),
        (3, 1, PaddingSpec::Valid, 1, false),
        (3, 1, same(1), 2, false),
    ];
    for (kernel, stride, padding, dilation, replaced) in cases {
        let case = format!("{kernel}x{kernel} stride {stride} {padding:?} dilation {dilation}");
        let (model, x) = tract_conv(
            DataFormat::NCHW,
            &[1, 4, 10, 10],
            8,
            kernel,
            stride,
            padding,
            dilation,
        )?;
        let expected = model.clone().into_optimized()?.into_runnable()?;
        let expected = expected.run(tvec![x.clone().into_tvalue()])?;
        let mut ours = model.into_decluttered()?;
        let changed = substitute_decluttered(&mut ours, Isa::best())?;
        assert_eq!(
            changed,
            usize::from(replaced && Isa::best().avx2()),
            "{case}"
        );
        // The bias is the kernel's: nothing after it.
        let last = ours.node(ours.outputs[0].node);
        assert_eq!(last.op_is::<DirectConv>(), changed == 1, "{case}: {last}");
        let got = ours.into_optimized()?.into_runnable()?;
        let got = got.run(tvec![x.into_tvalue()])?;
        assert_close(&got[0], &expected[0], 1e-4, &case)?;
    }
    Ok(())
}

/// tract's f32 product of an input with constant weights `[O, I]`,
/// optimised, against the 1x1 convolution in its place, on the forms
/// tract's declutter makes of 1x1 convolutions (a batch axis of 1 or
/// none, one to three position axes, channels first or last in the
/// input and in the output, in one or two chunks, positions in one or
/// two spans, fewer than a tile, one); forms whose channels are
/// between positions or whose positions change order are left to
/// tract.
#[test]
fn replaces_products() -> TractResult<()> {
    let cases: &[(&str, &[usize], usize, bool)] = &[
        ("NIHW,OI->NOHW", &[1, 5, 7, 9], 6, true),
        ("IHW,OI->NOHW", &[16, 20, 8], 12, true),
        ("IH,OI->OH", &[40, 33], 9, true),
        ("NIH,OI->OH", &[1, 70, 30], 10, true),
        ("NIH,OI->NOH", &[1, 3, 1000], 17, true),
        ("HWI,OI->OHW", &[6, 5, 4], 8, true),
        ("NHaI,OI->OH", &[1, 37, 1, 20], 9, true),
        ("NHI,OI->NOH", &[1, 19, 70], 12, true),
        ("IH,OI->NHO", &[20, 37], 11, true),
        ("IHW,OI->HWO", &[4, 6, 5], 8, true),
        ("HWI,OI->HWO", &[7, 5, 3], 10, true),
        ("HI,OI->OH", &[1000, 20], 9, true),
        ("IH,OI->HO", &[20, 700], 9, true),
        ("NI,OI->NO", &[1, 256], 70, true),
        ("IH,OI->HO", &[20, 3], 10, true),
        ("HIW,OI->OHW", &[5, 4, 6], 8, false),
        ("IHW,OI->HOW", &[4, 6, 5], 8, false),
        ("HWI,OI->WHO", &[6, 5, 4], 8, false),
        ("IHW,OI->OWH", &[4, 6, 5], 8, false),
        // Batches: channels first per image, by spans and per
        // position; the images' axes first in both.
        ("NIH,OI->NOH", &[2, 4, 6], 8, true),
        ("NIH,OI->NOH", &[3, 20, 700], 9, true),
        ("NIHW,OI->NOHW", &[2, 5, 7, 9], 6, true),
        ("NMIH,OI->NMOH", &[2, 3, 20, 70], 9, true),
        ("NHI,OI->NOH", &[3, 70, 20], 12, true),
        ("NIH,OI->NHO", &[3, 20, 70], 11, true),
        ("NHI,OI->NHO", &[3, 70, 20], 12, true),
        ("NIH,OI->ONH", &[3, 20, 70], 11, false),
        ("NIH,OI->HNO", &[3, 20, 70], 11, false),
        ("INH,OI->NOH", &[20, 3, 70], 11, false),
    ];
    for &(expr, shape, channels_out, replaced) in cases {
        let axes: AxesMapping = expr.parse()?;
        let channels_in = shape[expr.find('I').context("I")?];
        let product = EinSum {
            axes,
            operating_dt: f32::datum_type(),
            q_params: None,
        };
        let weights = values(channels_out * channels_in, 4);
        let weights = Tensor::from_shape(&[channels_out, channels_in], &weights)?;
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(shape))?;
        let w = model.add_const("w", weights)?;
        let y = model.wire_node("product", product, &[x, w])?;
        model.select_output_outlets(&y)?;
        let x = Tensor::from_shape(shape, &values(shape.iter().product(), 5))?;
        let expected = model.clone().into_optimized()?.into_runnable()?;
        let expected = expected.run(tvec![x.clone().into_tvalue()])?;
        let ours = replacing(&model, &model.nodes()[2], Isa::best()).map(|found| found.op);
        assert_eq!(ours.is_some(), replaced, "{expr} on {shape:?}");
        if let Some(ours) = ours {
            for kernel in tile_kernels(Isa::best()) {
                let tile = kernel.tile;
                let got = ours.run_on(&[&x], kernel)?;
                assert_close(
                    &got,
                    &expected[0],
                    1e-4,
                    &format!("{expr} on {shape:?}, tile {tile}"),
                )?;
            }
        }
    }
    Ok(())
}

/// A ReLU after a 3x3 or a 1x1 convolution (tract's `Max` with a
/// constant zero, after the bias) is taken into the kernel, with tract's
/// values; a `Max` with another constant is left to tract.
/// A 1x1 convolution over a `Concat` (the estimators' inputs), which
/// tract's declutter makes one product per concatenated input and their
/// sum: one convolution of the three inputs, by spans of tiles (9 x 9
/// positions, a piece of more than a chunk of channels) and per
/// position (2 x 3), every tile this CPU has.
#[test]
fn takes_the_sum_over_a_concat() -> TractResult<()> {
    let pieces = [40, 24, 70];
    for [height, width] in [[9, 9], [2, 3]] {
        let case = format!("{pieces:?} channels at {height} x {width}");
        let channels_in = pieces.iter().sum();
        let (mut model, _) = tract_conv(
            DataFormat::NCHW,
            &[1, channels_in, height, width],
            12,
            1,
            1,
            PaddingSpec::Valid,
            1,
        )?;
        let conv = model.outputs[0].node;
        let mut xs = tvec![];
        let mut sources = tvec![];
        for (k, &channels) in pieces.iter().enumerate() {
            let shape = [1, channels, height, width];
            sources.push(model.add_source(format!("x{k}"), f32::fact(shape))?);
            xs.push(Tensor::from_shape(
                &shape,
                &values(channels * height * width, k + 6),
            )?);
        }
        let concat = model.wire_node(
            "concat",
            tract_onnx::tract_core::ops::array::TypedConcat { axis: 1 },
            &sources,
        )?;
        model.add_edge(concat[0], InletId::new(conv, 0))?;
        let zero = model.add_const("zero", tensor4(&[[[[0.0f32]]]]))?;
        let relu = model.wire_node(
            "relu",
            tract_onnx::tract_core::ops::math::max(),
            &[model.outputs[0], zero],
        )?;
        model.select_output_outlets(&relu)?;
        model.set_input_outlets(&sources)?;
        let model = model.into_decluttered()?;
        let inputs: TVec<TValue> = xs.iter().map(|x| x.clone().into_tvalue()).collect();
        let expected = model.clone().into_optimized()?.into_runnable()?;
        let expected = expected.run(inputs.clone())?;
        // The chain's first product (on every target; substituted where
        // the tiles run).
        let first = model.nodes().iter().find(|node| node.op_is::<EinSum>());
        let found =
            replacing(&model, first.context("a product")?, Isa::best()).context(case.clone())?;
        let op = found.op;
        assert_eq!(
            (op.pieces.as_slice(), op.activation, found.inputs.len()),
            (pieces.as_slice(), Activation::Relu, pieces.len()),
            "{case}"
        );
        let xs: TVec<&Tensor> = xs.iter().collect();
        for kernel in tile_kernels(Isa::best()) {
            let tile = kernel.tile;
            let got = op.run_on(&xs, kernel)?;
            assert_close(&got, &expected[0], 1e-4, &format!("{case}, tile {tile}"))?;
        }
        let mut ours = model;
        let changed = substitute_decluttered(&mut ours, Isa::best())?;
        assert_eq!(changed, usize::from(Isa::best().avx2()), "{case}");
        let last = ours.node(ours.outputs[0].node);
        assert_eq!(
            last.op_is::<DirectConv>(),
            Isa::best().avx2(),
            "{case}: {last}"
        );
        let got = ours.into_optimized()?.into_runnable()?.run(inputs)?;
        assert_close(&got[0], &expected[0], 1e-4, &case)?;
    }
    Ok(())
}

#[test]
fn takes_the_relu() -> TractResult<()> {
    let same = PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]);
    let cases = [
        (3, same, 0.0, true),
        (1, PaddingSpec::Valid, 0.0, true),
        (
            3,
            PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]),
            0.5,
            false,
        ),
    ];
    for (kernel, padding, floor, taken) in cases {
        let case = format!("{kernel}x{kernel}, max with {floor}");
        let (mut model, x) =
            tract_conv(DataFormat::NCHW, &[1, 4, 10, 10], 8, kernel, 1, padding, 1)?;
        let conv = model.outputs[0];
        let floor = model.add_const("floor", tensor4(&[[[[floor as f32]]]]))?;
        let y = model.wire_node(
            "relu",
            tract_onnx::tract_core::ops::math::max(),
            &[conv, floor],
        )?;
        model.select_output_outlets(&y)?;
        let expected = model.clone().into_optimized()?.into_runnable()?;
        let expected = expected.run(tvec![x.clone().into_tvalue()])?;
        let mut ours = model.into_decluttered()?;
        let changed = substitute_decluttered(&mut ours, Isa::best())?;
        let last = ours.node(ours.outputs[0].node);
        let relu = last
            .op_as::<DirectConv>()
            .is_some_and(|op| op.activation == Activation::Relu);
        assert_eq!(relu, taken && changed == 1, "{case}: {last}");
        let got = ours.into_optimized()?.into_runnable()?;
        let got = got.run(tvec![x.into_tvalue()])?;
        assert_close(&got[0], &expected[0], 1e-4, &case)?;
    }
    Ok(())
}

/// The output plus another input, then a ReLU (a ResNet block's
/// shortcut; the other terms of a split sum), is taken into the
/// kernel (where this CPU has its tiles) with tract's values: 3x3
/// with padding 1 and dilation 4
/// (phases), the shortcut an input of its own, and 1x1 by spans and
/// per position (5 positions) with a term of one value per channel and
/// one of the output's shape, one image and a batch of three (a value
/// per channel of each image); left to tract where the
/// convolution's output is read elsewhere too (its own ReLU added to
/// it), and where one value per channel is for every image of a batch
/// (tract's broadcast).
#[test]
fn takes_an_added_input() -> TractResult<()> {
    let cases: [(usize, usize, &[usize], usize, bool); 11] = [
        (3, 1, &[1, 8, 10, 10], 8, true),
        (3, 4, &[1, 5, 12, 16], 8, true),
        (3, 1, &[2, 8, 10, 10], 8, true),
        (1, 1, &[1, 6, 1, 700], 12, false),
        (1, 1, &[1, 6, 1, 700], 12, true),
        (1, 1, &[1, 6, 1, 5], 12, false),
        (1, 1, &[1, 6, 1, 5], 12, true),
        (1, 1, &[3, 6, 1, 700], 12, false),
        (1, 1, &[3, 6, 1, 700], 12, true),
        (1, 1, &[3, 6, 1, 5], 12, false),
        (1, 1, &[3, 6, 1, 5], 12, true),
    ];
    for (kernel, dilation, shape, channels_out, same) in cases {
        let case =
            format!("{kernel}x{kernel} on {shape:?}, dilation {dilation}, same shape {same}");
        let pad = if kernel == 3 { dilation } else { 0 };
        let padding = PaddingSpec::Explicit(tvec![pad; 2], tvec![pad; 2]);
        let (mut model, x) = tract_conv(
            DataFormat::NCHW,
            shape,
            channels_out,
            kernel,
            1,
            padding,
            dilation,
        )?;
        let conv = model.outputs[0];
        let mut output: TVec<usize> = shape.into();
        output[1] = channels_out;
        let other: TVec<usize> = if same {
            output.clone()
        } else {
            tvec![shape[0], channels_out, 1, 1]
        };
        let count = other.iter().product();
        let b = Tensor::from_shape(&other, &values(count, 9))?;
        let shortcut = model.add_source("b", f32::fact(&other))?;
        let sum = model.wire_node(
            "add",
            tract_onnx::tract_core::ops::math::add(),
            &[conv, shortcut],
        )?;
        let zero = model.add_const("zero", tensor4(&[[[[0.0f32]]]]))?;
        let y = model.wire_node(
            "relu",
            tract_onnx::tract_core::ops::math::max(),
            &[sum[0], zero],
        )?;
        model.select_output_outlets(&y)?;
        let found = against_tract(model, tvec![x.clone().into_tvalue(), b.into_tvalue()])?;
        let last = found.model.node(found.model.outputs[0].node);
        let taken = last.op_as::<DirectConv>().is_some_and(|op| {
            op.activation == Activation::Relu
                && op.added == Some(if same { Added::Same } else { Added::PerChannel })
        });
        // Where this CPU has the tiles.
        assert_eq!(taken, Isa::best().avx2(), "{case}: {last}");
        assert_close(&found.ours, &found.tract, 1e-4, &case)?;
    }
    // One value per channel for each of three images: tract's.
    let (mut model, x) = tract_conv(
        DataFormat::NCHW,
        &[3, 6, 1, 700],
        12,
        1,
        1,
        PaddingSpec::Valid,
        1,
    )?;
    let conv = model.outputs[0];
    let b = Tensor::from_shape(&[1, 12, 1, 1], &values(12, 9))?;
    let term = model.add_source("b", f32::fact([1, 12, 1, 1]))?;
    let sum = model.wire_node(
        "add",
        tract_onnx::tract_core::ops::math::add(),
        &[conv, term],
    )?;
    model.select_output_outlets(&sum)?;
    let found = against_tract(model, tvec![x.into_tvalue(), b.into_tvalue()])?;
    let added = found.model.nodes().iter().any(|node| {
        node.op_as::<DirectConv>()
            .is_some_and(|op| op.added.is_some())
    });
    assert!(!added, "one value per channel for a batch");
    assert_close(
        &found.ours,
        &found.tract,
        1e-4,
        "one value per channel for a batch",
    )?;
    // The convolution plus its own ReLU: read twice.
    let padding = PaddingSpec::Explicit(tvec![1; 2], tvec![1; 2]);
    let (mut model, x) = tract_conv(DataFormat::NCHW, &[1, 4, 9, 9], 8, 3, 1, padding, 1)?;
    let conv = model.outputs[0];
    let zero = model.add_const("zero", tensor4(&[[[[0.0f32]]]]))?;
    let relu = model.wire_node(
        "relu",
        tract_onnx::tract_core::ops::math::max(),
        &[conv, zero],
    )?;
    let sum = model.wire_node(
        "add",
        tract_onnx::tract_core::ops::math::add(),
        &[conv, relu[0]],
    )?;
    model.select_output_outlets(&sum)?;
    let found = against_tract(model, tvec![x.into_tvalue()])?;
    let added = found.model.nodes().iter().any(|node| {
        node.op_as::<DirectConv>()
            .is_some_and(|op| op.added.is_some())
    });
    assert!(!added, "its own output");
    assert_close(&found.ours, &found.tract, 1e-4, "its own output")?;
    Ok(())
}

/// A max pool over the whole last axis after a 1x1 convolution, with
/// its ReLU or without (PointNet++'s max over neighbours), is taken
/// into the kernel with tract's values (where this CPU has the
/// kernel's tiles), over one span and several, runs of 16 and 32 (by
/// groups of 16 runs and one at a time) and of 20, one image and
/// batches of two and three, a NaN last in the first
/// run's input (never the maximum; 0 after the ReLU); left to tract
/// where the positions are too few, where runs of K would straddle
/// spans, or where the window is not the whole axis.
/// Each convolution of an optimised model prefetches the weights of
/// the one its plan runs next, the last none (three chained 3x3
/// convolutions); the plan's values are tract's.
#[test]
fn links_each_convolution_to_the_next() -> TractResult<()> {
    if !Isa::best().avx2() {
        return Ok(());
    }
    let shape = [1, 4, 8, 8];
    let mut model = TypedModel::default();
    let mut y = model.add_source("x", f32::fact(shape))?;
    for (i, (channels_in, channels_out)) in [(4, 6), (6, 8), (8, 4)].into_iter().enumerate() {
        let spec = PoolSpec::new(
            DataFormat::NCHW,
            tvec![3, 3],
            PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]),
            None,
            None,
            channels_in,
            channels_out,
        );
        y = wire_conv(&mut model, &format!("conv{i}"), y, spec, 2 * i + 1)?;
    }
    model.select_output_outlets(&[y])?;
    let x = Tensor::from_shape(&shape, &values(shape.iter().product(), 9))?;
    let expected = model.clone().into_optimized()?.into_runnable()?;
    let expected = expected.run(tvec![x.clone().into_tvalue()])?;
    let mut ours = model.into_decluttered()?;
    substitute_decluttered(&mut ours, Isa::best())?;
    let mut ours = ours.into_optimized()?;
    prefetch_next(&mut ours)?;
    let convs: Vec<&DirectConv> = ours
        .eval_order_opt_ram()?
        .into_iter()
        .filter_map(|id| ours.node(id).op_as::<DirectConv>())
        .collect();
    assert_eq!(convs.len(), 3);
    for pair in convs.windows(2) {
        let next = pair[0].next.as_ref().expect("a next convolution");
        assert!(Arc::ptr_eq(next, &pair[1].weights));
    }
    assert!(convs[2].next.is_none());
    let got = ours.into_runnable()?.run(tvec![x.into_tvalue()])?;
    assert_close(&got[0], &expected[0], 1e-4, "three convolutions")
}

#[test]
fn takes_the_max_over_neighbours() -> TractResult<()> {
    let cases = [
        (1, 16, 32, 32, true),
        (1, 64, 16, 16, true),
        (1, 20, 20, 20, true),
        (3, 16, 32, 32, true),
        (2, 64, 16, 16, true),
        (1, 3, 8, 8, false),
        (1, 40, 20, 20, false),
        (1, 16, 32, 16, false),
    ];
    for ((n, m, k, window, taken), relu) in cases
        .into_iter()
        .flat_map(|case| [(case, true), (case, false)])
    {
        let case = format!("{n} x {m} x {k}, window {window}, ReLU {relu}");
        let (mut model, mut x) = tract_conv(
            DataFormat::NCHW,
            &[n, 4, m, k],
            8,
            1,
            1,
            PaddingSpec::Valid,
            1,
        )?;
        x.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?[k - 1] = f32::NAN;
        let conv = model.outputs[0];
        let zero = model.add_const("zero", tensor4(&[[[[0.0f32]]]]))?;
        let activated = if relu {
            model.wire_node(
                "relu",
                tract_onnx::tract_core::ops::math::max(),
                &[conv, zero],
            )?
        } else {
            tvec![conv]
        };
        let spec = PoolSpec {
            data_format: DataFormat::NCHW,
            kernel_shape: tvec![1, window],
            padding: PaddingSpec::Valid,
            dilations: None,
            strides: Some(tvec![1, window]),
            input_channels: 8,
            output_channels: 8,
        };
        let y = model.wire_node("max", MaxPool::new(spec, None), &activated)?;
        model.select_output_outlets(&y)?;
        let expected = model.clone().into_optimized()?.into_runnable()?;
        let expected = expected.run(tvec![x.clone().into_tvalue()])?;
        let mut ours = model.into_decluttered()?;
        substitute_decluttered(&mut ours, Isa::best())?;
        let last = ours.node(ours.outputs[0].node);
        let pooled = last
            .op_as::<DirectConv>()
            .is_some_and(|op| op.pooled == Some(k));
        assert_eq!(pooled, taken && Isa::best().avx2(), "{case}: {last}");
        let got = ours.into_optimized()?.into_runnable()?;
        let got = got.run(tvec![x.into_tvalue()])?;
        assert_close(&got[0], &expected[0], 1e-4, &case)?;
    }
    Ok(())
}

/// On two threads ([`on_two_threads`]) each convolution large enough
/// runs in two halves ([`DirectConv::halves`]: one image's blocks of
/// output channels, a batch's images, or an odd batch's images but
/// the last, then the last one's blocks), with the values of one
/// thread bit for bit: 3x3 of one image (eight blocks, four each) and
/// 16 to 32 of a batch of three (one image each, then the third's
/// four blocks, two each), dilation 4 (three blocks: two and one),
/// 1x1 with a value per channel or a same-shape term (three blocks,
/// the last of four channels), a max over runs of 16, and channels
/// last out (not split).
#[test]
fn splits_across_two_threads() -> TractResult<()> {
    use super::super::on_two_threads;
    let images = || Layout::Images { batched: true };
    let channels = |shape: [usize; 3], last: bool| Layout::Channels {
        images: 1,
        output_shape: shape[..].into(),
        input_channels_last: false,
        output_channels_last: last,
    };
    // Side, dilation, channels out and in, layout, input shape.
    let one_by_one = |output: [usize; 3], last: bool| {
        (1, 0, (20, 256), channels(output, last), [1, 256, 1, 8192])
    };
    let convolutions = [
        (3, 1, (64, 64), images(), [1, 64, 32, 32]),
        (3, 1, (32, 16), images(), [3, 16, 24, 24]),
        (3, 4, (24, 256), images(), [1, 256, 32, 32]),
        one_by_one([1, 20, 8192], false),
        one_by_one([1, 20, 8192], false),
        one_by_one([1, 20, 512], false),
        one_by_one([1, 8192, 20], true),
    ];
    let added = [
        None,
        None,
        None,
        Some(Added::PerChannel),
        Some(Added::Same),
        None,
        None,
    ];
    for (k, ((side, dilation, (out, into), layout, shape), added)) in
        convolutions.into_iter().zip(added).enumerate()
    {
        let case = format!("{side}x{side}, dilation {dilation}, {into} to {out} on {shape:?}");
        let weights = values(out * into * side * side, 7);
        let mut op = DirectConv::new(
            side,
            dilation,
            &weights,
            &values(out, 8),
            (out, into),
            layout,
            Isa::best(),
        )?;
        op.activation = Activation::Relu;
        op.added = added;
        op.pooled = (k == 5).then_some(16);
        let mut inputs = vec![Tensor::from_shape(
            &shape,
            &values(shape.iter().product(), 9),
        )?];
        let term = match added {
            Some(Added::Same) => Some(vec![1, out, 8192]),
            Some(Added::PerChannel) => Some(vec![1, out, 1]),
            None => None,
        };
        if let Some(term) = term {
            let count = term.iter().product();
            inputs.push(Tensor::from_shape(&term, &values(count, 10))?);
        }
        let inputs: Vec<&Tensor> = inputs.iter().collect();
        let one = op.run_pieces(&inputs)?;
        let both = on_two_threads(|| op.run_pieces(&inputs))?;
        assert_eq!(one, both, "{case}");
    }
    // Which halves: one image's blocks, a batch's images, an odd
    // batch's images in turn where the last one's blocks split (3x3,
    // 64 to 64 at 32 x 32), and two and one where they do not (16 to
    // 16 at 16 x 16).
    type Cut = (Range<usize>, Range<usize>);
    let cases: [(usize, usize, usize, bool, [Cut; 2]); 5] = [
        (64, 32, 1, false, [(0..1, 0..4), (0..1, 4..8)]),
        (64, 32, 2, false, [(0..1, 0..8), (1..2, 0..8)]),
        (64, 32, 3, true, [(0..2, 0..8), (2..3, 0..8)]),
        (64, 32, 5, true, [(0..4, 0..8), (4..5, 0..8)]),
        (16, 16, 3, false, [(0..2, 0..2), (2..3, 0..2)]),
    ];
    for (channels, side, count, in_turn, wanted) in cases {
        let case = format!("{count} images of {channels} channels at {side} x {side}");
        let op = DirectConv::new(
            3,
            1,
            &values(channels * channels * 9, 7),
            &values(channels, 8),
            (channels, channels),
            images(),
            Isa::best(),
        )?;
        let per_image = channels * side * side;
        let xs = vec![0.0; count * per_image];
        let mut ys = vec![0.0; count * per_image];
        let pieces = [&xs[..]];
        let part = Part {
            xs: &pieces,
            all_images: count,
            images: 0..count,
            ys: &mut ys,
            added: None,
            blocks: 0..channels / BLOCK,
            height: side,
            width: side,
            next: &[],
        };
        let (a, b) = match op.halves(part) {
            Halves::Two(a, b) if !in_turn => (a, b),
            Halves::InTurn(a, b) if in_turn => (a, b),
            _ => bail!("{case}: not the halves wanted"),
        };
        let got = [a, b].map(|part| {
            let per_image = side * side * part.blocks.len() * BLOCK;
            assert_eq!(part.ys.len(), part.images.len() * per_image, "{case}");
            (part.images, part.blocks)
        });
        assert_eq!(got, wanted, "{case}");
    }
    Ok(())
}

/// A PReLU after a convolution as the export writes it (two clips:
/// tract's `Max` and `Min` with zero, the second times the slope,
/// their sum) is taken into the kernel with tract's values, NaN
/// included; without the slope's product (a sum of both clips) it is
/// left to tract.
#[test]
fn takes_the_prelu() -> TractResult<()> {
    use tract_onnx::tract_core::ops::math::{add, max, min, mul};
    for with_slope in [true, false] {
        let case = format!("slope: {with_slope}");
        let padding = PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]);
        let (mut model, x) = tract_conv(DataFormat::NCHW, &[1, 4, 10, 10], 8, 3, 1, padding, 1)?;
        let conv = model.outputs[0];
        let zero = model.add_const("zero", tensor4(&[[[[0.0f32]]]]))?;
        let slope = model.add_const("slope", tensor4(&[[[[0.25f32]]]]))?;
        let positive = model.wire_node("max", max(), &[conv, zero])?[0];
        let mut negative = model.wire_node("min", min(), &[conv, zero])?[0];
        if with_slope {
            negative = model.wire_node("mul", mul(), &[negative, slope])?[0];
        }
        let y = model.wire_node("add", add(), &[positive, negative])?;
        model.select_output_outlets(&y)?;
        let mut values = x.clone();
        values.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?[17] = f32::NAN;
        for x in [x, values] {
            let expected = model.clone().into_optimized()?.into_runnable()?;
            let expected = expected.run(tvec![x.clone().into_tvalue()])?;
            let mut ours = model.clone().into_decluttered()?;
            let changed = substitute_decluttered(&mut ours, Isa::best())?;
            let last = ours.node(ours.outputs[0].node);
            let prelu = last.op_as::<DirectConv>().map(|op| op.activation);
            let wanted = (with_slope && changed == 1).then_some(Activation::PRelu { slope: 0.25 });
            assert_eq!(prelu, wanted, "{case}: {last}");
            let got = ours.into_optimized()?.into_runnable()?;
            let got = got.run(tvec![x.into_tvalue()])?;
            assert_close(&got[0], &expected[0], 1e-4, &case)?;
        }
    }
    Ok(())
}
