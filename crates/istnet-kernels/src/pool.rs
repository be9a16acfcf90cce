//! Max pools of f32 or u8 NCHW images over a window of rows and columns,
//! any stride and padding (the ResNet stem's 3x3, stride 2, padding 1, in
//! the float graphs and on the int8 graph's uint8 activations):
//! [`WindowMax`].
//!
//! tract 0.23 runs such a pool (`OptMaxPool`) through its generic patch
//! visitor, one window and one value at a time. Here each output
//! row is first the maximum, value by value, of its window's input rows
//! (whole rows at once, which the compiler makes vector maxima), then
//! each output the maximum of its window's columns in that row: for the
//! ResNet stem's three columns by two, of consecutive pairs of the row
//! padded with the lowest value (loads the compiler makes vector loads
//! and shuffles); else a column of the window at a time (for strides 1
//! and 2 a constant stride). On x86 both passes are compiled for AVX2,
//! and u8 images' for AVX-512 BW, where the [`Isa`] has them (`cargo
//! bench --bench kernels -- window_max` compares tract's and this).
//!
//! The maxima are tract's: from the type's lowest value (`f32::MIN`, 0), a
//! value replaces the running maximum only when greater (so NaN never
//! does), over the window's values inside the image only (the padding is
//! no value). Of equal values tract keeps the first by rows of the window,
//! this kernel the first by columns: only a zero's sign can tell them
//! apart.

use std::cell::RefCell;
use std::ops::Range;

use super::strided;
use crate::Isa;

use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{OptMaxPool, PoolSpec};
use tract_onnx::tract_core::ops::nn::DataFormat;

/// A max pool of NCHW images of one size and type (f32 or u8): `window`
/// rows by columns, moved by `stride`, the window of output (0, 0)
/// starting `before` rows above and columns left of the image.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct WindowMax {
    window: [usize; 2],
    stride: [usize; 2],
    before: [usize; 2],
    /// Input height and width.
    input: [usize; 2],
    /// Output height and width.
    output: [usize; 2],
    datum_type: DatumType,
    /// The instructions of its passes.
    isa: Isa,
}

thread_local! {
    /// One row of maxima over a window's input rows, reused (f32 images).
    static ROW: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// The same for u8 images.
    static BYTE_ROW: RefCell<Vec<u8>> = const { RefCell::new(Vec::new()) };
}

impl WindowMax {
    /// The pool of tract's `spec` on NCHW images of `input` (height,
    /// width) of `datum_type`, if it is f32 or u8 with no dilation, in the
    /// instructions of `isa`; `None` for what it does not compute.
    pub fn new(
        spec: &PoolSpec,
        input: [usize; 2],
        datum_type: DatumType,
        isa: Isa,
    ) -> Option<WindowMax> {
        let ones = |v: &Option<TVec<usize>>| v.as_ref().is_none_or(|v| v.iter().all(|&d| d == 1));
        let &[rows, columns] = spec.kernel_shape.as_slice() else {
            return None;
        };
        let stride = match &spec.strides {
            None => [1, 1],
            Some(s) => match s.as_slice() {
                &[y, x] => [y, x],
                _ => return None,
            },
        };
        let typed = [DatumType::F32, DatumType::U8].contains(&datum_type);
        if spec.data_format != DataFormat::NCHW
            || !ones(&spec.dilations)
            || stride.contains(&0)
            || !typed
        {
            return None;
        }
        let padded = spec
            .padding
            .compute(&input, &spec.kernel_shape, &[1, 1], &stride);
        let [y, x] = padded.as_slice() else {
            return None;
        };
        Some(WindowMax {
            window: [rows, columns],
            stride,
            before: [y.pad_before, x.pad_before],
            input,
            output: [y.convoluted, x.convoluted],
            datum_type,
            isa,
        })
    }

    /// The substitute for tract's `pool` on `input`, if it is a max pool
    /// of f32 or u8 NCHW images with no index output.
    pub(super) fn replacing(pool: &OptMaxPool, input: &TypedFact, isa: Isa) -> Option<WindowMax> {
        let shape = input.shape.as_concrete()?;
        let &[_, _, height, width] = shape else {
            return None;
        };
        pool.with_index_outputs.is_none().then_some(())?;
        WindowMax::new(&pool.pool_spec, [height, width], input.datum_type, isa)
    }

    /// The input rows of output row `y`'s window inside the image.
    fn rows(&self, y: usize) -> Range<usize> {
        let start = y * self.stride[0];
        let first = start.saturating_sub(self.before[0]);
        let end = (start + self.window[0]).saturating_sub(self.before[0]);
        first.min(self.input[0])..end.min(self.input[0])
    }

    /// The pool of `input`, `[N, C, H, W]` of the size and type it was
    /// made for.
    pub fn run(&self, input: &Tensor) -> TractResult<Tensor> {
        let shape = input.shape();
        let &[n, c, height, width] = shape else {
            bail!("WindowMax: input of shape {shape:?}, wanted NCHW");
        };
        ensure!(
            [height, width] == self.input && input.datum_type() == self.datum_type,
            "WindowMax: input {:?} of {shape:?}, wanted {:?} of {:?} by {:?}",
            input.datum_type(),
            self.datum_type,
            self.input[0],
            self.input[1]
        );
        let [rows, columns] = self.output;
        let mut output = Tensor::zero_dt(self.datum_type, &[n, c, rows, columns])?;
        let xs = input.try_as_plain_ram()?;
        let mut ys = output.try_as_plain_ram_mut()?;
        if self.datum_type == DatumType::U8 {
            let (xs, ys) = (xs.as_slice::<u8>()?, ys.as_slice_mut::<u8>()?);
            BYTE_ROW.with_borrow_mut(|row| self.pool_in(xs, ys, 0, row));
        } else {
            let (xs, ys) = (xs.as_slice::<f32>()?, ys.as_slice_mut::<f32>()?);
            ROW.with_borrow_mut(|row| self.pool_in(xs, ys, f32::MIN, row));
        }
        Ok(output)
    }

    /// [`pool`](Self::pool) in the instructions of the pool's [`Isa`].
    fn pool_in<T: Maximum>(&self, xs: &[T], ys: &mut [T], lowest: T, row: &mut Vec<T>) {
        #[cfg(target_arch = "x86_64")]
        {
            if self.isa.avx512_vnni() && T::WIDE {
                // SAFETY: an `Isa` at avx512vnni (the level with AVX-512
                // BW) exists only where the CPU has AVX-512F and BW and
                // AVX2 (`Isa::new`).
                return unsafe { self.pool_avx512(xs, ys, lowest, row) };
            }
            if self.isa.avx2() {
                // SAFETY: one at avx2 only where it has AVX2.
                return unsafe { self.pool_avx2(xs, ys, lowest, row) };
            }
        }
        self.pool(xs, ys, lowest, row)
    }

    /// [`pool`](Self::pool) compiled for AVX-512.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx2")]
    unsafe fn pool_avx512<T: Maximum>(&self, xs: &[T], ys: &mut [T], lowest: T, row: &mut Vec<T>) {
        self.pool(xs, ys, lowest, row)
    }

    /// [`pool`](Self::pool) compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn pool_avx2<T: Maximum>(&self, xs: &[T], ys: &mut [T], lowest: T, row: &mut Vec<T>) {
        self.pool(xs, ys, lowest, row)
    }

    /// The pooled images `ys` of the images `xs`: every output the
    /// [`Maximum::max`] of the running maximum and each of its window's
    /// values, from `lowest`; `row` the reused row of maxima over a
    /// window's input rows, `before` values of `lowest` ahead of it and
    /// as many after it as the last window reaches.
    #[inline(always)]
    fn pool<T: Maximum>(&self, xs: &[T], ys: &mut [T], lowest: T, row: &mut Vec<T>) {
        let [height, width] = self.input;
        let [rows, columns] = self.output;
        if xs.is_empty() || ys.is_empty() {
            return;
        }
        let before = self.before[1];
        // One value more than the last window reaches: the pairs below
        // end with the first of a whole pair.
        let reach = (columns - 1) * self.stride[1] + self.window[1] + 1;
        row.clear();
        row.resize(reach.max(before + width), lowest);
        // The stem's three columns by two: output x is the maximum of
        // pair x and the first of pair x + 1 of the padded row, whose
        // padding, `lowest`, changes no maximum (the row's maxima are
        // never below it, nor NaN).
        let pairs = self.window[1] == 3 && self.stride[1] == 2;
        for (image, pooled) in xs
            .chunks_exact(height * width)
            .zip(ys.chunks_exact_mut(rows * columns))
        {
            for (y, pooled) in pooled.chunks_exact_mut(columns).enumerate() {
                let inside = &mut row[before..before + width];
                inside.fill(lowest);
                let lines = self.rows(y);
                for line in image[lines.start * width..lines.end * width].chunks_exact(width) {
                    for (m, &v) in inside.iter_mut().zip(line) {
                        *m = m.max(v);
                    }
                }
                if pairs {
                    let pairs = row.as_chunks::<2>().0;
                    for ((out, pair), next) in pooled.iter_mut().zip(pairs).zip(&pairs[1..]) {
                        *out = pair[0].max(pair[1]).max(next[0]);
                    }
                    continue;
                }
                let row = &row[before..before + width];
                pooled.fill(lowest);
                for k in 0..self.window[1] {
                    let (stride, before) = (self.stride[1], self.before[1]);
                    let outputs = strided::inside(stride, before, width, k, columns);
                    if outputs.is_empty() {
                        continue;
                    }
                    let first = outputs.start * stride + k - before;
                    strided::each(&mut pooled[outputs], &row[first..], stride, |m, v| {
                        *m = m.max(v);
                    });
                }
            }
        }
    }
}

/// The values a [`WindowMax`] pools, and tract's maximum of them.
trait Maximum: Copy {
    /// Whether the passes run faster compiled for AVX-512 than for AVX2
    /// (the stem's pools in `tract_check --profile`: u8's do, f32's not).
    #[cfg(target_arch = "x86_64")]
    const WIDE: bool;

    /// `value` where it is greater than `self`, else `self` (so NaN never
    /// replaces a maximum).
    fn max(self, value: Self) -> Self;
}

impl Maximum for f32 {
    #[cfg(target_arch = "x86_64")]
    const WIDE: bool = false;
    #[inline(always)]
    fn max(self, value: f32) -> f32 {
        if value > self {
            value
        } else {
            self
        }
    }
}

impl Maximum for u8 {
    #[cfg(target_arch = "x86_64")]
    const WIDE: bool = true;
    #[inline(always)]
    fn max(self, value: u8) -> u8 {
        Ord::max(self, value)
    }
}

impl Op for WindowMax {
    fn name(&self) -> StaticName {
        "WindowMax".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{:?} window, stride {:?}, from {:?}, {:?} to {:?}",
            self.window, self.stride, self.before, self.input, self.output
        )])
    }

    op_as_typed_op!();
}

eval_by_run!(WindowMax);

impl TypedOp for WindowMax {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let input = inputs.first().context("WindowMax: no input")?;
        let mut shape = input.shape.clone();
        ensure!(
            shape.rank() == 4,
            "WindowMax: input of rank {}",
            shape.rank()
        );
        shape.set(2, self.output[0].to_dim());
        shape.set(3, self.output[1].to_dim());
        Ok(tvec!(self.datum_type.fact(shape)))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::substitute;
    use crate::Isa;
    use tract_onnx::tract_core::ops::cnn::{MaxPool, PaddingSpec};

    /// tract's max pool, optimised, against the substitute: windows with
    /// and without padding, strides 1 and 2, an output row whose window
    /// reaches past the image (ONNX's ceil mode); f32 values of both signs
    /// (a padding read as 0 would show), NaN, infinities, and a window of
    /// negative infinity and NaN only (`f32::MIN`, as tract gives); the
    /// same windows on u8 images, with 0 and 255; at every level of this
    /// CPU.
    #[test]
    fn matches_tract_max_pool() -> TractResult<()> {
        let cases = [
            (
                [3, 3],
                [2, 2],
                PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]),
                [11, 12],
            ),
            (
                [3, 3],
                [1, 1],
                PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]),
                [7, 5],
            ),
            ([2, 2], [2, 2], PaddingSpec::Valid, [8, 6]),
            ([3, 3], [2, 2], PaddingSpec::Valid, [7, 9]),
            (
                [3, 3],
                [2, 2],
                PaddingSpec::Explicit(tvec![2, 2], tvec![0, 0]),
                [6, 7],
            ),
            (
                [3, 2],
                [2, 1],
                PaddingSpec::Explicit(tvec![0, 1], tvec![2, 0]),
                [9, 4],
            ),
            (
                [3, 3],
                [2, 2],
                PaddingSpec::ExplicitOnnxPool(tvec![0, 0], tvec![0, 0], true),
                [8, 8],
            ),
        ];
        for (window, stride, padding, [height, width]) in cases {
            let case = format!("{window:?} by {stride:?}, {padding:?}, {height} x {width}");
            let shape = [2, 3, height, width];
            let mut xs: Vec<f32> = (0..shape.iter().product::<usize>())
                .map(|i| ((i * 7919 + 13) % 251) as f32 * 0.25 - 31.0)
                .collect();
            xs[5] = f32::NAN;
            xs[width + 2] = f32::INFINITY;
            xs[2 * width * height + 1] = f32::NEG_INFINITY;
            xs[..2].fill(f32::NEG_INFINITY);
            xs[width..width + 2].fill(f32::NAN);
            let bytes: Vec<u8> = (0..xs.len())
                .map(|i| match i % 17 {
                    3 => 0,
                    5 => 255,
                    _ => ((i * 7919 + 13) % 251) as u8,
                })
                .collect();
            for input in [
                Tensor::from_shape(&shape, &xs)?,
                Tensor::from_shape(&shape, &bytes)?,
            ] {
                same_as_tract(&case, window, stride, &padding, input)?;
            }
        }
        Ok(())
    }

    /// tract's optimised max pool of `input` and the substitute's, the
    /// same bytes.
    fn same_as_tract(
        case: &str,
        window: [usize; 2],
        stride: [usize; 2],
        padding: &PaddingSpec,
        input: Tensor,
    ) -> TractResult<()> {
        let shape: [usize; 4] = input.shape().try_into()?;
        let case = format!("{case}, {:?}", input.datum_type());
        let pool = MaxPool {
            pool_spec: PoolSpec {
                data_format: DataFormat::NCHW,
                kernel_shape: window[..].into(),
                padding: padding.clone(),
                dilations: None,
                strides: Some(stride[..].into()),
                input_channels: 3,
                output_channels: 3,
            },
            with_index_outputs: None,
        };
        let mut model = TypedModel::default();
        let source = model.add_source("x", input.datum_type().fact(shape))?;
        let out = model.wire_node("pool", pool, &[source])?;
        model.select_output_outlets(&out)?;
        let model = model.into_optimized()?;
        let want = model
            .clone()
            .into_runnable()?
            .run(tvec!(input.clone().into()))?;
        let want = want[0].try_as_plain_ram()?;
        for isa in Isa::supported() {
            let case = format!("{case} at {isa}");
            let mut model = model.clone();
            assert_eq!(substitute(&mut model, isa), 1, "{case}");
            let got = model.into_runnable()?.run(tvec!(input.clone().into()))?;
            assert_eq!(got[0].shape(), want.shape(), "{case}");
            assert_eq!(got[0].datum_type(), want.datum_type(), "{case}");
            assert_eq!(
                got[0].try_as_plain_ram()?.as_bytes(),
                want.as_bytes(),
                "{case}"
            );
        }
        Ok(())
    }

    /// Hand-derived: 3x3, stride 2, padding 1 on one 3 x 4 image of
    /// negative values: output (0, 0) is the maximum of the top-left 2 x 2
    /// (the padding no value), output (1, 1) that of rows 1 and 2, columns
    /// 1 to 3.
    #[test]
    fn pools_a_hand_case() -> TractResult<()> {
        let spec = PoolSpec {
            data_format: DataFormat::NCHW,
            kernel_shape: tvec![3, 3],
            padding: PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]),
            dilations: None,
            strides: Some(tvec![2, 2]),
            input_channels: 1,
            output_channels: 1,
        };
        let pool = WindowMax::new(&spec, [3, 4], DatumType::F32, Isa::best()).context("a pool")?;
        let xs = [
            -1.0f32, -2.0, -3.0, -4.0, -5.0, -6.0, -7.0, -8.0, -9.0, -10.0, -11.0, -12.0,
        ];
        let y = pool.run(&Tensor::from_shape(&[1, 1, 3, 4], &xs)?)?;
        assert_eq!(y.shape(), &[1, 1, 2, 2]);
        assert_eq!(
            y.try_as_plain_ram()?.as_slice::<f32>()?,
            [-1.0, -2.0, -5.0, -6.0]
        );
        let wrong = pool.run(&Tensor::zero::<f32>(&[1, 1, 4, 4])?);
        assert!(wrong.is_err_and(|e| e.to_string().contains("[1, 1, 4, 4]")));
        Ok(())
    }
}
