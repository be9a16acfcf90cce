//! Products of f32 tensors with a constant matrix that has a few nonzero
//! values per output, summed over those alone: [`SparseProduct`].
//!
//! The export computes every bilinear resizing (the pyramid pooling's
//! priors and the three x2 upsamplings of the RGB extractor) as
//! `A_h · x · A_w^T` with constant interpolation matrices (docs/MODEL.md,
//! "Rewrites for tract"), two matrix products of which tract makes dense
//! ones: 48 multiply-adds per value of the last upsampling where two
//! matrix entries are nonzero, the first product's output moved to
//! another axis order, and the second's input packed into panels. Here
//! the matrix is kept as its nonzero
//! entries per output index, in order of the contracted index, and each
//! output value sums its own entries only, from zero, with the same fused
//! multiply-adds in the same order as a dense product's nonzero terms: for
//! finite inputs the values are tract's (a zero entry times a finite
//! value adds nothing). A NaN or an infinity reaches only the outputs
//! whose entries read it, where the dense product spreads NaN over its
//! whole row or column.

use std::ops::Range;

use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::{as_op, op_as_typed_op};

use super::{constant_input, in_halves};
use crate::Isa;

/// The most nonzero entries per output a product here takes (bilinear
/// interpolation has two, one where a source coordinate is a sample's).
const MAX_ENTRIES: usize = 4;

/// The values of an output row [`SparseProduct::rows`] sums at once: four
/// NEON registers, two of AVX2.
const LANES: usize = 16;

/// Which axis of the input the constant matrix contracts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Contracted {
    /// The second-to-last: `A · x` for A `[O, K]` and x `[.., K, N]`,
    /// each output row a sum of whole input rows.
    Rows,
    /// The last: `x · B` for x `[.., M, K]` and B `[K, O]`.
    Columns,
}

/// `A · x` or `x · B` (see [`Contracted`]) of an f32 tensor x (of rank 1
/// or more for `x · B`, 2 or more for `A · x`) with a constant f32 matrix
/// of at most four nonzero entries per output index, into x's shape with
/// the contracted axis of length O (or that shape with axes of length 1
/// added or dropped).
#[derive(Debug, Clone, PartialEq)]
pub struct SparseProduct {
    contracted: Contracted,
    /// The length K of the contracted axis.
    length: usize,
    /// The number O of output indices.
    outputs: usize,
    /// Entries per output index: the most nonzero ones any has.
    width: usize,
    /// Entry e of output index o is at `e * outputs + o` of `indices`
    /// (its contracted index) and `values`: o's nonzero entries in
    /// increasing contracted index, then zeros at its last index (at 0
    /// where it has none), which add nothing to finite sums. By entry,
    /// then output: eight outputs' e-th entries are one vector.
    indices: Vec<i32>,
    values: Vec<f32>,
    /// For [`Contracted::Columns`] in AVX-512 and NEON, per whole run of
    /// 16 outputs, the first of the 16 inputs all its entries read (every
    /// bilinear resizing's runs read at most 16): one load of those and a
    /// permutation (NEON: table lookups) per entry, not a gather. None
    /// where a run reads more (or there is no whole run).
    firsts: Option<Vec<usize>>,
    /// The same for the outputs after the whole runs (NEON's quads of
    /// them): none where there are none or their reads do not fit in 16.
    tail_first: Option<usize>,
    /// The output's shape where it is not x's with O on the contracted
    /// axis but has axes of length 1 added or dropped (tract's `bmk,kn->abmn`).
    shape: Option<TVec<usize>>,
    /// The instructions of its sums.
    isa: Isa,
}

impl Eq for SparseProduct {}

impl SparseProduct {
    /// The product with `matrix(o, k)`, the matrix's value for output
    /// index o < `outputs` and contracted index k < `length`, summed in
    /// the instructions of `isa`; `None` where some output has more than
    /// four nonzero entries.
    pub fn new(
        contracted: Contracted,
        outputs: usize,
        length: usize,
        matrix: impl Fn(usize, usize) -> f32,
        isa: Isa,
    ) -> Option<SparseProduct> {
        let nonzero: Vec<Vec<(usize, f32)>> = (0..outputs)
            .map(|o| {
                (0..length)
                    .map(|k| (k, matrix(o, k)))
                    .filter(|&(_, value)| value != 0.0)
                    .collect()
            })
            .collect();
        let width = nonzero.iter().map(Vec::len).max().unwrap_or(0).max(1);
        if width > MAX_ENTRIES || i32::try_from(length).is_err() {
            return None;
        }
        let (mut indices, mut values) = (vec![0; width * outputs], vec![0.0; width * outputs]);
        for (o, entries) in nonzero.iter().enumerate() {
            let last = entries.last().map_or(0, |&(k, _)| k);
            let padding = std::iter::repeat_n((last, 0.0), width - entries.len());
            for (e, (k, value)) in entries.iter().copied().chain(padding).enumerate() {
                // Below `length`, which fits i32 (checked above).
                indices[e * outputs + o] = k as i32;
                values[e * outputs + o] = value;
            }
        }
        let columns = contracted == Contracted::Columns;
        let firsts = columns
            .then(|| windows(&indices, outputs, width, length))
            .flatten();
        let tail_first = columns
            .then(|| window(&indices, outputs, width, length, outputs / 16 * 16..outputs))
            .flatten();
        Some(SparseProduct {
            contracted,
            length,
            outputs,
            width,
            indices,
            values,
            firsts,
            tail_first,
            shape: None,
            isa,
        })
    }

    /// The product tract's `product` at `node` of a decluttered `model`
    /// computes, if one of its inputs is an f32 constant matrix with at
    /// most four nonzero entries per output index, contracted with the
    /// other's second-to-last or last axis, the output that input's shape
    /// with the matrix's other length on that axis; with the input it
    /// reads.
    pub fn replacing(
        model: &TypedModel,
        node: &TypedNode,
        product: &EinSum,
        isa: Isa,
    ) -> Option<(SparseProduct, OutletId)> {
        let [first, second] = node.inputs.as_slice() else {
            return None;
        };
        let facts = [
            model.outlet_fact(*first).ok()?,
            model.outlet_fact(*second).ok()?,
        ];
        let slot = facts.iter().position(|fact| fact.konst.is_some())?;
        let x = facts[1 - slot];
        let (matrix_shape, values) = constant_input::<f32>(model, node, slot)?;
        let shape = x.shape.as_concrete()?;
        let output = node.outputs.first()?.fact.shape.as_concrete()?;
        let rank = shape.len();
        let plain = x.konst.is_none()
            && x.datum_type == f32::datum_type()
            && facts[slot].datum_type == f32::datum_type()
            && product.operating_dt == f32::datum_type()
            && product.q_params.is_none()
            && matrix_shape.len() == 2
            && rank >= 1;
        if !plain {
            return None;
        }
        // Each axis's position in x, in the matrix and in the output; the
        // others of x and the output, but those of length 1 on one side.
        let (mut contracted, mut kept, mut others) = (None, None, vec![]);
        for axis in product.axes.iter_all_axes() {
            let at = |positions: &TVec<usize>| match positions.as_slice() {
                [] => Some(None),
                [p] => Some(Some(*p)),
                _ => None,
            };
            let positions = (
                at(&axis.inputs[1 - slot])?,
                at(&axis.inputs[slot])?,
                at(&axis.outputs[0])?,
            );
            match positions {
                (Some(i), Some(m), None) => contracted = Some((i, m)),
                (None, Some(m), Some(o)) => kept = Some((o, m)),
                (Some(i), None, Some(_)) if shape[i] == 1 => (),
                (Some(i), None, Some(o)) => others.push((i, o)),
                (Some(i), None, None) if shape[i] == 1 => (),
                (None, None, Some(o)) if output[o] == 1 => (),
                _ => return None,
            }
        }
        let ((axis, length_at), (output_axis, outputs_at)) = (contracted?, kept?);
        let (length, outputs) = (matrix_shape[length_at], matrix_shape[outputs_at]);
        let contracted = match rank - axis {
            2 => Contracted::Rows,
            1 => Contracted::Columns,
            _ => return None,
        };
        // The other axes in the same order, on the same side of the
        // contracted and the kept axis: the output is x's values in order.
        others.sort();
        let in_order = others.windows(2).all(|w| w[0].1 < w[1].1)
            && others.iter().all(|&(i, o)| (i < axis) == (o < output_axis));
        (in_order
            && length_at != outputs_at
            && shape[axis] == length
            && output[output_axis] == outputs)
            .then_some(())?;
        let mut op = SparseProduct::new(
            contracted,
            outputs,
            length,
            |o, k| {
                let (row, column) = if outputs_at == 0 { (o, k) } else { (k, o) };
                values[row * matrix_shape[1] + column]
            },
            isa,
        )?;
        let mut natural = shape.to_vec();
        natural[axis] = outputs;
        if natural != output {
            op.shape = Some(output.into());
        }
        Some((op, node.inputs[1 - slot]))
    }

    /// The product of `input`.
    pub fn run(&self, input: &Tensor) -> TractResult<Tensor> {
        let shape = input.shape();
        let axis = self.axis(shape.len());
        let wrong = || {
            format!(
                "SparseProduct: input {:?} of {shape:?}, wanted f32 with {} on its {:?} axis",
                input.datum_type(),
                self.length,
                self.contracted
            )
        };
        let axis = axis
            .filter(|&axis| shape[axis] == self.length && input.datum_type() == f32::datum_type())
            .with_context(wrong)?;
        let mut output_shape: TVec<usize> = shape.into();
        output_shape[axis] = self.outputs;
        if let Some(shape) = &self.shape {
            ensure!(
                shape.iter().product::<usize>() == output_shape.iter().product::<usize>(),
                "SparseProduct: input of {:?} for an output of {shape:?}",
                input.shape()
            );
            output_shape = shape.clone();
        }
        let row: usize = shape[axis + 1..].iter().product();
        if output_shape.iter().product::<usize>() == 0 {
            return Tensor::zero::<f32>(&output_shape);
        }
        // SAFETY: every value is written before it is read: `sum` writes every
        // output value.
        let mut output = unsafe { Tensor::uninitialized::<f32>(&output_shape)? };
        let xs = input.try_as_plain_ram()?;
        let xs = xs.as_slice::<f32>()?;
        let mut ys = output.try_as_plain_ram_mut()?;
        let ys = ys.as_slice_mut::<f32>()?;
        // By the products' independent matrices (a channel's rows or
        // columns each).
        let matrix = self.length * row;
        in_halves(ys, self.outputs * row, |matrices, ys| {
            let xs = &xs[matrices.start * matrix..matrices.end * matrix];
            #[cfg(target_arch = "x86_64")]
            if self.isa.avx2() {
                if self.isa.avx512() {
                    // SAFETY: an `Isa` at avx512 exists only where the CPU
                    // has AVX-512F, AVX2 and FMA (`Isa::new`).
                    unsafe { self.sum_avx512(xs, ys, row) };
                } else {
                    // SAFETY: one at avx2 only where it has AVX2 and FMA.
                    unsafe { self.sum_avx2(xs, ys, row) };
                }
                return Ok(());
            }
            self.sum::<false, false>(xs, ys, row);
            Ok(())
        })?;
        Ok(output)
    }

    /// The contracted axis of an input of rank `rank`, if it has one.
    fn axis(&self, rank: usize) -> Option<usize> {
        rank.checked_sub(match self.contracted {
            Contracted::Rows => 2,
            Contracted::Columns => 1,
        })
    }

    /// [`sum`](Self::sum) compiled for AVX2 and FMA: the rows' sums in
    /// eight lanes, each multiply-add one instruction.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn sum_avx2(&self, xs: &[f32], ys: &mut [f32], row: usize) {
        self.sum::<true, false>(xs, ys, row)
    }

    /// [`sum`](Self::sum) compiled for AVX-512F, AVX2 and FMA: the
    /// columns' whole runs of 16 outputs by permutations of 16 inputs
    /// ([`SparseProduct::firsts`]), the rest as in AVX2; the rows by
    /// vectors of 16 ([`rows_avx512`](Self::rows_avx512)).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn sum_avx512(&self, xs: &[f32], ys: &mut [f32], row: usize) {
        self.sum::<true, true>(xs, ys, row)
    }

    /// The outputs `ys` of the inputs `xs`, the contracted axis's indices
    /// `row` values apart (1 for [`Contracted::Columns`]); with AVX2's
    /// gathers where `AVX2`, AVX-512's permutations where `AVX512`
    /// (inlined in [`sum_avx2`](Self::sum_avx2) and
    /// [`sum_avx512`](Self::sum_avx512)).
    #[inline(always)]
    fn sum<const AVX2: bool, const AVX512: bool>(&self, xs: &[f32], ys: &mut [f32], row: usize) {
        let outputs = self.outputs;
        for (xs, ys) in xs
            .chunks_exact(self.length * row)
            .zip(ys.chunks_exact_mut(outputs * row))
        {
            if row == 1 {
                self.columns::<AVX2, AVX512>(xs, ys);
                continue;
            }
            #[cfg(target_arch = "x86_64")]
            if AVX512 {
                // SAFETY: AVX-512F is enabled where this is inlined with
                // `AVX512` (`sum_avx512`).
                unsafe { self.rows_avx512(xs, ys, row) };
                continue;
            }
            self.rows(xs, ys, row);
        }
    }

    /// The output rows `ys` of a [`Contracted::Rows`] product of the
    /// rows `xs` (`row` values each): each output row [`LANES`] values at
    /// a time, then four, then one ([`row_chunks`]), its entries' input
    /// rows multiplied and added from zero in an array the compiler keeps
    /// in vector registers (NEON's `fmla` where this is not inlined in
    /// [`sum_avx2`](Self::sum_avx2)), one store.
    #[inline(always)]
    fn rows(&self, xs: &[f32], ys: &mut [f32], row: usize) {
        let outputs = self.outputs;
        for (o, ys) in ys.chunks_exact_mut(row).enumerate() {
            let entries = (0..self.width)
                .map(|e| {
                    (
                        self.indices[e * outputs + o] as usize,
                        self.values[e * outputs + o],
                    )
                })
                .filter(|&(_, value)| value != 0.0);
            let done = row_chunks::<LANES>(xs, row, 0, ys, entries.clone());
            let done = row_chunks::<4>(xs, row, done, &mut ys[done..], entries.clone());
            row_chunks::<1>(xs, row, done, &mut ys[done..], entries);
        }
    }

    /// The output rows `ys` of a [`Contracted::Rows`] product of the
    /// rows `xs` (`row` values each) in AVX-512: each output row 16
    /// values at a time (the last vector masked), its entries' input rows
    /// multiplied and added in registers from zero, one store: the sums
    /// of the portable loop, without its passes over the output row.
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn rows_avx512(&self, xs: &[f32], ys: &mut [f32], row: usize) {
        use std::arch::x86_64::*;
        let outputs = self.outputs;
        for (o, ys) in ys.chunks_exact_mut(row).enumerate() {
            for start in (0..row).step_by(16) {
                let lanes = (row - start).min(16);
                let mask = ((1u32 << lanes) - 1) as __mmask16;
                let mut sum = _mm512_setzero_ps();
                for e in 0..self.width {
                    let (k, value) = (self.indices[e * outputs + o], self.values[e * outputs + o]);
                    if value == 0.0 {
                        continue;
                    }
                    let x = &xs[k as usize * row + start..][..lanes];
                    // SAFETY: the masked load reads the `lanes` values of
                    // `x` alone.
                    let x = unsafe { _mm512_maskz_loadu_ps(mask, x.as_ptr()) };
                    sum = _mm512_fmadd_ps(x, _mm512_set1_ps(value), sum);
                }
                let ys = &mut ys[start..][..lanes];
                // SAFETY: the masked store writes the `lanes` values of
                // `ys` alone.
                unsafe { _mm512_mask_storeu_ps(ys.as_mut_ptr(), mask, sum) };
            }
        }
    }

    /// One row `ys` of a [`Contracted::Columns`] product of the row `xs`
    /// (of the contracted length): where `AVX512` and the runs allow,
    /// 16 outputs at a time, each entry a permutation of the 16 inputs
    /// the run reads; then, where `AVX2`, eight outputs at a time, each
    /// entry a gather of eight inputs.
    #[inline(always)]
    fn columns<const AVX2: bool, const AVX512: bool>(&self, xs: &[f32], ys: &mut [f32]) {
        let (outputs, xs) = (self.outputs, &xs[..self.length]);
        #[cfg(target_arch = "x86_64")]
        let first = {
            use std::arch::x86_64::*;
            let mut done = 0;
            if let (true, Some(firsts)) = (AVX512, &self.firsts) {
                for (run, &first) in firsts.iter().enumerate() {
                    let start = run * 16;
                    // SAFETY: AVX-512F is enabled where this is inlined
                    // with `AVX512` (`sum_avx512`); the load reads the
                    // inputs from `first` below `length` (the lanes past
                    // it zero), every index of the run's entries is below
                    // first + 16 (`windows`), and `start + 16 <= outputs`;
                    // `ys` holds `outputs` values.
                    unsafe {
                        let inside = (self.length - first).min(16);
                        let window = _mm512_maskz_loadu_ps(
                            ((1u32 << inside) - 1) as __mmask16,
                            xs.as_ptr().add(first),
                        );
                        let base = _mm512_set1_epi32(first as i32);
                        let mut sum = _mm512_setzero_ps();
                        for e in 0..self.width {
                            let at = e * outputs + start;
                            let k = _mm512_loadu_si512(self.indices.as_ptr().add(at).cast());
                            let x = _mm512_permutexvar_ps(_mm512_sub_epi32(k, base), window);
                            let value = _mm512_loadu_ps(self.values.as_ptr().add(at));
                            sum = _mm512_fmadd_ps(x, value, sum);
                        }
                        _mm512_storeu_ps(ys.as_mut_ptr().add(start), sum);
                    }
                }
                done = firsts.len() * 16;
            }
            let whole = if AVX2 { outputs / 8 * 8 } else { done };
            for (start, ys) in (done..whole).step_by(8).zip(ys[done..].chunks_exact_mut(8)) {
                // SAFETY: AVX2 and FMA are enabled where this is inlined
                // with `AVX2` (`sum_avx2`); every index is below `length`, the length
                // of `xs`; `start + 8 <= outputs`, so each entry's eight
                // indices and values are inside their vectors; `ys` holds
                // 8 values.
                unsafe {
                    let mut sum = _mm256_setzero_ps();
                    for e in 0..self.width {
                        let at = e * outputs + start;
                        let k = _mm256_loadu_si256(self.indices.as_ptr().add(at).cast());
                        let x = _mm256_i32gather_ps::<4>(xs.as_ptr(), k);
                        let value = _mm256_loadu_ps(self.values.as_ptr().add(at));
                        sum = _mm256_fmadd_ps(x, value, sum);
                    }
                    _mm256_storeu_ps(ys.as_mut_ptr(), sum);
                }
            }
            whole
        };
        #[cfg(target_arch = "aarch64")]
        let first = if self.isa.neon() {
            self.windows_neon(xs, ys)
        } else {
            0
        };
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        let first = 0;
        for (o, y) in ys.iter_mut().enumerate().skip(first) {
            let mut sum = 0.0;
            for e in 0..self.width {
                let at = e * outputs + o;
                sum = xs[self.indices[at] as usize].mul_add(self.values[at], sum);
            }
            *y = sum;
        }
    }

    /// Whether some output has fewer nonzero entries than the contracted
    /// length: whether the sums skip terms a dense product computes.
    pub fn skips_terms(&self) -> bool {
        self.width < self.length
    }

    /// The outputs of one row `ys` of a [`Contracted::Columns`] product
    /// of the row `xs` that [`SparseProduct::firsts`] and
    /// [`SparseProduct::tail_first`] have windows for, in NEON: whole runs
    /// of 16, then the tail's whole quads; the number of outputs written.
    #[cfg(target_arch = "aarch64")]
    fn windows_neon(&self, xs: &[f32], ys: &mut [f32]) -> usize {
        let whole = self.firsts.as_ref().map_or(0, |firsts| {
            for (run, (&first, ys)) in firsts.iter().zip(ys.chunks_exact_mut(16)).enumerate() {
                self.window_neon(xs, first, run * 16, ys);
            }
            firsts.len() * 16
        });
        let Some(first) = self.tail_first.filter(|_| whole == self.outputs / 16 * 16) else {
            return whole;
        };
        let quads = (self.outputs - whole) / 4 * 4;
        self.window_neon(xs, first, whole, &mut ys[whole..whole + quads]);
        whole + quads
    }

    /// The outputs `ys` (whole quads) from output `start` on, whose
    /// entries read inputs `first` to `first + 15` alone: those 16 inputs
    /// in four registers, each entry of four outputs one table lookup
    /// (`tbl`) of their four inputs, multiplied and added from zero.
    #[cfg(target_arch = "aarch64")]
    fn window_neon(&self, xs: &[f32], first: usize, start: usize, ys: &mut [f32]) {
        use std::arch::aarch64::*;
        let outputs = self.outputs;
        assert!(
            start + ys.len() <= outputs && ys.len().is_multiple_of(4),
            "SparseProduct: outputs {start}.. ({}) of {outputs}",
            ys.len()
        );
        // The inputs from `first`, zeros past the row's end (which no
        // entry reads).
        let mut padded = [0.0f32; 16];
        let window = match xs.get(first..first + 16) {
            Some(window) => window,
            None => {
                let inside = &xs[first.min(xs.len())..];
                padded[..inside.len()].copy_from_slice(inside);
                &padded[..]
            }
        };
        // SAFETY: NEON is part of every aarch64 target; `window` holds 16
        // values; `start + ys.len() <= outputs` (checked), so each entry's
        // four indices and values at `at` are inside their vectors; each
        // quad of `ys` holds 4 values.
        unsafe {
            let w = window.as_ptr().cast::<u8>();
            let table = uint8x16x4_t(
                vld1q_u8(w),
                vld1q_u8(w.add(16)),
                vld1q_u8(w.add(32)),
                vld1q_u8(w.add(48)),
            );
            let base = vdupq_n_s32(first as i32);
            // Input i of the window is bytes 4i to 4i + 3 of the table:
            // i · 0x04040404 + 0x03020100 in each 32-bit lane.
            let (spread, bytes) = (vdupq_n_u32(0x0404_0404), vdupq_n_u32(0x0302_0100));
            for (quad, ys) in ys.chunks_exact_mut(4).enumerate() {
                let mut sum = vdupq_n_f32(0.0);
                for e in 0..self.width {
                    let at = e * outputs + start + quad * 4;
                    let k = vsubq_s32(vld1q_s32(self.indices.as_ptr().add(at)), base);
                    let lanes = vmlaq_u32(bytes, vreinterpretq_u32_s32(k), spread);
                    let x = vqtbl4q_u8(table, vreinterpretq_u8_u32(lanes));
                    let value = vld1q_f32(self.values.as_ptr().add(at));
                    sum = vfmaq_f32(sum, vreinterpretq_f32_u8(x), value);
                }
                vst1q_f32(ys.as_mut_ptr(), sum);
            }
        }
    }
}

/// The whole chunks of `N` values of `ys`, an output row from value
/// `start` on, of the entries' input rows (`(k, value)`: the row at
/// `k · row` of `xs`, `row` values long): each chunk summed in an array
/// the compiler keeps in registers, then stored; the end of the chunks,
/// from the row's first value.
#[inline(always)]
fn row_chunks<const N: usize>(
    xs: &[f32],
    row: usize,
    start: usize,
    ys: &mut [f32],
    entries: impl Iterator<Item = (usize, f32)> + Clone,
) -> usize {
    let (whole, _) = ys.as_chunks_mut::<N>();
    for (c, ys) in whole.iter_mut().enumerate() {
        let mut sum = [0.0f32; N];
        for (k, value) in entries.clone() {
            let x = &xs[k * row + start + c * N..][..N];
            for (s, x) in sum.iter_mut().zip(x) {
                *s = x.mul_add(value, *s);
            }
        }
        *ys = sum;
    }
    start + whole.len() * N
}

/// [`SparseProduct::firsts`] of a product's `indices` (`width` entries
/// of `outputs`, below `length`): per whole run of 16 outputs, the
/// first of 16 inputs (or of all, where fewer) that hold every index its
/// entries read; none where some run's do not fit in 16, or where there
/// are fewer than 16 outputs.
fn windows(indices: &[i32], outputs: usize, width: usize, length: usize) -> Option<Vec<usize>> {
    if outputs < 16 {
        return None;
    }
    (0..outputs / 16)
        .map(|run| window(indices, outputs, width, length, run * 16..run * 16 + 16))
        .collect()
}

/// The first of 16 inputs (or of all, where fewer) that hold every index
/// the entries of the outputs `run` read (of a product's `indices`, as
/// in [`windows`]); none where they do not fit in 16 or `run` is empty.
fn window(
    indices: &[i32],
    outputs: usize,
    width: usize,
    length: usize,
    run: Range<usize>,
) -> Option<usize> {
    let read = (0..width).flat_map(|e| &indices[e * outputs..][run.clone()]);
    let (low, high) = read.fold((i32::MAX, -1), |(low, high), &k| (low.min(k), high.max(k)));
    let first = usize::try_from(low).ok()?.min(length.saturating_sub(16));
    (usize::try_from(high).ok()? < first + 16).then_some(first)
}

impl Op for SparseProduct {
    fn name(&self) -> StaticName {
        "SparseProduct".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{:?}, {} to {}, {} entries each",
            self.contracted, self.length, self.outputs, self.width
        )])
    }

    op_as_typed_op!();
}

eval_by_run!(SparseProduct);

impl TypedOp for SparseProduct {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let input = inputs.first().context("SparseProduct: no input")?;
        if let Some(shape) = &self.shape {
            return Ok(tvec!(f32::fact(shape.iter().collect::<TVec<_>>())));
        }
        let mut shape = input.shape.clone();
        let axis = self
            .axis(shape.len())
            .context("SparseProduct: input of too low a rank")?;
        shape.set(axis, self.outputs.to_dim());
        Ok(tvec!(f32::fact(shape)))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::substitute_decluttered;
    use crate::testing::{assert_close, values};

    /// (outputs, length) bilinear interpolation matrix of PyTorch's source
    /// coordinates, corners aligned or not (as training/model.py's
    /// `interpolation_matrix`).
    fn bilinear(n_in: usize, n_out: usize, align_corners: bool) -> Vec<f32> {
        let mut a = vec![0.0; n_out * n_in];
        for o in 0..n_out {
            let source = if align_corners {
                o as f32 * (n_in - 1) as f32 / (n_out - 1).max(1) as f32
            } else {
                ((o as f32 + 0.5) * n_in as f32 / n_out as f32 - 0.5).max(0.0)
            };
            let low = (source.floor() as usize).min(n_in - 1);
            let high = (low + 1).min(n_in - 1);
            let frac = source - low as f32;
            a[o * n_in + low] += 1.0 - frac;
            a[o * n_in + high] += frac;
        }
        a
    }

    /// An (outputs, length) matrix whose row o has `o % 5` nonzero
    /// entries (the last rows four, one none), spread over the row.
    fn scattered(outputs: usize, length: usize) -> Vec<f32> {
        let mut a = vec![0.0; outputs * length];
        let entries = values(outputs * 4, 3);
        for o in 0..outputs {
            for e in 0..(o % 5).min(length) {
                a[o * length + (o * 7 + e * 5) % length] = entries[o * 4 + e];
            }
        }
        a
    }

    /// A one-node model: tract's `EinSum` of `axes` with the constant
    /// `matrix` of `matrix_shape` in input `slot` and a source of `shape`
    /// in the other; with an input for it.
    fn product(
        axes: &str,
        slot: usize,
        matrix_shape: [usize; 2],
        matrix: &[f32],
        shape: &[usize],
    ) -> TractResult<(TypedModel, Tensor)> {
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(shape))?;
        let a = model.add_const("a", Tensor::from_shape(&matrix_shape, matrix)?)?;
        let inputs = if slot == 0 { [a, x] } else { [x, a] };
        let op = EinSum::new(axes.parse()?, f32::datum_type());
        let out = model.wire_node("product", op, &inputs)?;
        model.select_output_outlets(&out)?;
        let n = shape.iter().product();
        Ok((model, Tensor::from_shape(shape, &values(n, 1))?))
    }

    /// The paths this CPU runs: the portable one, AVX2's where it has
    /// them and (the run's) AVX-512's where it has those.
    fn paths(op: &SparseProduct, x: &Tensor) -> TractResult<Vec<Tensor>> {
        let mut outputs = vec![];
        let (xs, row) = (
            x.try_as_plain_ram()?,
            op.axis(x.rank())
                .map_or(1, |a| x.shape()[a + 1..].iter().product()),
        );
        let mut shape: TVec<usize> = x.shape().into();
        shape[op.axis(x.rank()).context("rank")?] = op.outputs;
        let shape = op.shape.clone().unwrap_or(shape);
        let mut portable = Tensor::zero::<f32>(&shape)?;
        let mut ys = portable.try_as_plain_ram_mut()?;
        op.sum::<false, false>(xs.as_slice::<f32>()?, ys.as_slice_mut::<f32>()?, row);
        outputs.push(portable);
        #[cfg(target_arch = "x86_64")]
        if Isa::best().avx2() {
            let mut avx2 = Tensor::zero::<f32>(&shape)?;
            let mut ys = avx2.try_as_plain_ram_mut()?;
            // SAFETY: the best `Isa` here has AVX2 and FMA (checked above).
            unsafe { op.sum_avx2(xs.as_slice::<f32>()?, ys.as_slice_mut::<f32>()?, row) };
            outputs.push(avx2);
        }
        outputs.push(op.run(x)?);
        Ok(outputs)
    }

    /// tract's dense products against both paths, every orientation of
    /// the matrix and of its axes in the product, bilinear matrices (the
    /// export's, corners aligned or not, up and down, the last upsampling's
    /// 48 to 96) and scattered ones with zero to four entries per output,
    /// lengths no multiple of the eight lanes, rows of one vector of 16
    /// and of three, ranks 1 to 4; the x2
    /// resizings' columns by windows of 16 inputs where they have 16
    /// outputs, the scattered ones not.
    #[test]
    fn matches_tract_products() -> TractResult<()> {
        // (axes, matrix slot, whether the matrix is stored [O, K],
        // contracted axis length K, outputs O, x's shape with K at '_').
        let forms: &[(&str, usize, bool, &[usize])] = &[
            ("mk,bkn->bmn", 0, true, &[3, 0, 13]),
            ("km,bkn->bmn", 0, false, &[2, 0, 9]),
            ("bkn,mk->bmn", 1, true, &[1, 0, 16]),
            ("mk,bkn->bmn", 0, true, &[2, 0, 37]),
            ("mk,kn->mn", 0, true, &[0, 5]),
            ("bmk,kn->bmn", 1, false, &[3, 7, 0]),
            ("bmk,nk->bmn", 1, true, &[2, 5, 0]),
            ("kn,bmk->bmn", 0, false, &[1, 1, 0]),
            ("mk,k->m", 0, true, &[0]),
            ("acmk,kn->acmn", 1, false, &[2, 3, 4, 0]),
            ("bmk,kn->abmn", 1, false, &[3, 2, 0]),
            ("abkn,mk->bmn", 1, true, &[1, 3, 0, 5]),
            ("bmk,kn->bmnc", 1, false, &[2, 4, 0]),
        ];
        let matrices: [(&str, usize, usize, Vec<f32>); 6] = [
            ("x2 corners", 24, 12, bilinear(12, 24, true)),
            ("x2 corners, 48 to 96", 96, 48, bilinear(48, 96, true)),
            ("x2", 19, 9, bilinear(9, 19, false)),
            ("down", 5, 12, bilinear(12, 5, false)),
            ("from 1", 6, 1, bilinear(1, 6, false)),
            ("scattered", 21, 17, scattered(21, 17)),
        ];
        for &(axes, slot, stored_ok, shape) in forms {
            for (name, outputs, length, a) in &matrices {
                let (outputs, length) = (*outputs, *length);
                let (matrix_shape, matrix) = if stored_ok {
                    ([outputs, length], a.clone())
                } else {
                    let t: Vec<f32> = (0..length * outputs)
                        .map(|i| a[(i % outputs) * length + i / outputs])
                        .collect();
                    ([length, outputs], t)
                };
                let mut shape = shape.to_vec();
                let at = shape.iter().position(|&d| d == 0).context("K's place")?;
                shape[at] = length;
                let case = format!("{axes} {name} on {shape:?}");
                let (model, x) = product(axes, slot, matrix_shape, &matrix, &shape)?;
                let node = &model.nodes()[2];
                let einsum = node.op_as::<EinSum>().context("an EinSum")?;
                let (ours, input) = SparseProduct::replacing(&model, node, einsum, Isa::best())
                    .context(case.clone())?;
                assert_eq!(input, node.inputs[1 - slot], "{case}");
                // The x2 resizings' columns by windows of 16 inputs.
                let windows = ours.contracted == Contracted::Columns
                    && name.starts_with("x2")
                    && outputs >= 16;
                assert_eq!(ours.firsts.is_some(), windows, "{case}");
                // And the outputs after the whole runs, where there are.
                let tail = ours.contracted == Contracted::Columns
                    && !outputs.is_multiple_of(16)
                    && name.starts_with("x2");
                if tail {
                    assert!(ours.tail_first.is_some(), "{case}");
                }
                let tract = model.into_optimized()?.into_runnable()?;
                let expected = tract.run(tvec![x.clone().into_tvalue()])?;
                for got in paths(&ours, &x)? {
                    assert_close(&got, &expected[0], 1e-5, &case)?;
                }
            }
        }
        Ok(())
    }

    /// Hand-derived: rows (1, 2, 3) and (4, 5, 6) times a matrix of rows
    /// (0.5, 0.5, 0), (0, 0.25, 0.75), (0, 0, 0), (1, 0, 0): along the
    /// columns 1.5, 2.75, 0, 1 and 4.5, 5.75, 0, 4; along the rows of the
    /// transposed pair, the same transposed.
    #[test]
    fn sums_the_entries() -> TractResult<()> {
        let a = [0.5, 0.5, 0.0, 0.0, 0.25, 0.75, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        let expected = [1.5, 2.75, 0.0, 1.0, 4.5, 5.75, 0.0, 4.0];
        let columns =
            SparseProduct::new(Contracted::Columns, 4, 3, |o, k| a[o * 3 + k], Isa::best())
                .context("four entries at most")?;
        let x = Tensor::from_shape(&[2, 3], &[1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0])?;
        for got in paths(&columns, &x)? {
            assert_eq!(got.try_as_plain_ram()?.as_slice::<f32>()?, expected);
        }
        let rows = SparseProduct::new(Contracted::Rows, 4, 3, |o, k| a[o * 3 + k], Isa::best())
            .context("four entries at most")?;
        let x = Tensor::from_shape(&[3, 2], &[1.0f32, 4.0, 2.0, 5.0, 3.0, 6.0])?;
        let transposed: Vec<f32> = (0..8).map(|i| expected[(i % 2) * 4 + i / 2]).collect();
        for got in paths(&rows, &x)? {
            assert_eq!(got.try_as_plain_ram()?.as_slice::<f32>()?, transposed);
        }
        Ok(())
    }

    /// Left to tract: an output with five nonzero entries, a contracted
    /// axis before the last two, axes reordered in the output, two
    /// inputs that are not constant.
    #[test]
    fn replaces_only_what_it_computes() -> TractResult<()> {
        let dense = values(4 * 6, 2);
        let sparse = bilinear(6, 4, false);
        let cases: [(&str, &[f32], &[usize]); 5] = [
            ("mk,bkn->bmn", &dense, &[2, 6, 3]),
            ("mk,kbn->mbn", &sparse, &[6, 2, 3]),
            ("mk,bkn->bnm", &sparse, &[2, 6, 3]),
            ("mk,bkn->mbn", &sparse, &[2, 6, 3]),
            ("mk,bkna->bmn", &sparse, &[2, 6, 3, 1]),
        ];
        for (axes, matrix, shape) in cases {
            let (model, _) = product(axes, 0, [4, 6], matrix, shape)?;
            let node = &model.nodes()[2];
            let einsum = node.op_as::<EinSum>().context("an EinSum")?;
            assert!(
                SparseProduct::replacing(&model, node, einsum, Isa::best()).is_none(),
                "{axes}"
            );
        }
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact([2, 6, 3]))?;
        let a = model.add_source("a", f32::fact([4, 6]))?;
        let op = EinSum::new("mk,bkn->bmn".parse()?, f32::datum_type());
        model.wire_node("product", op, &[a, x])?;
        let node = &model.nodes()[2];
        let einsum = node.op_as::<EinSum>().context("an EinSum")?;
        assert!(SparseProduct::replacing(&model, node, einsum, Isa::best()).is_none());
        Ok(())
    }

    /// An input whose contracted axis has another length is refused, the
    /// shape named.
    #[test]
    fn refuses_other_inputs() -> TractResult<()> {
        let op = SparseProduct::new(
            Contracted::Rows,
            4,
            6,
            |o, k| bilinear(6, 4, true)[o * 6 + k],
            Isa::best(),
        )
        .context("two entries")?;
        let error = op
            .run(&Tensor::zero::<f32>(&[2, 5, 3])?)
            .expect_err("5 rows, not 6");
        assert!(error.to_string().contains("[2, 5, 3]"), "{error}");
        assert!(op.run(&Tensor::zero::<f32>(&[6])?).is_err(), "rank 1");
        Ok(())
    }

    /// The export's bilinear upsampling, both products, substituted in a
    /// decluttered model where this CPU runs it (x86 with AVX2 and FMA,
    /// aarch64), with tract's values.
    #[test]
    fn substitutes_both_products() -> TractResult<()> {
        let (height, width) = (7, 10);
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact([3, height, width]))?;
        let rows = Tensor::from_shape(&[2 * height, height], &bilinear(height, 2 * height, true))?;
        let columns: Vec<f32> = bilinear(width, 2 * width, true);
        let columns_t: Vec<f32> = (0..2 * width * width)
            .map(|i| columns[(i % (2 * width)) * width + i / (2 * width)])
            .collect();
        let columns = Tensor::from_shape(&[width, 2 * width], &columns_t)?;
        let (rows, columns) = (
            model.add_const("a_h", rows)?,
            model.add_const("a_w_t", columns)?,
        );
        let op = |axes: &str| -> TractResult<EinSum> {
            Ok(EinSum::new(axes.parse()?, f32::datum_type()))
        };
        let y = model.wire_node("rows", op("mk,bkn->bmn")?, &[rows, x])?;
        let z = model.wire_node("columns", op("bmk,kn->bmn")?, &[y[0], columns])?;
        model.select_output_outlets(&z)?;
        let input = Tensor::from_shape(&[3, height, width], &values(3 * height * width, 4))?;
        let mut ours = model.clone().into_decluttered()?;
        let changed = substitute_decluttered(&mut ours, Isa::best())?;
        let runs_here = Isa::best().avx2() || Isa::best().neon();
        assert_eq!(changed, if runs_here { 2 } else { 0 });
        let tract = model.into_optimized()?.into_runnable()?;
        let expected = tract.run(tvec![input.clone().into_tvalue()])?;
        let got = ours
            .into_optimized()?
            .into_runnable()?
            .run(tvec![input.into_tvalue()])?;
        assert_close(&got[0], &expected[0], 1e-5, "upsampling")
    }
}
