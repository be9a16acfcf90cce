//! The small operators: uint8 quantization ([`QuantizeU8`]),
//! dequantization ([`DequantizeU8`]) and the requantization of a sum
//! ([`RequantizedSum`]), the
//! subtraction of a repeated row ([`SubRepeated`]), and the maximum
//! ([`MaxOverLastAxis`]) and mean ([`MeanOverAxis`]) over one axis, each
//! giving tract's values where tract takes passes of its own.

use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cnn::{MaxPool, OptMaxPool, PaddingSpec, PoolSpec};
use tract_onnx::tract_core::ops::element_wise::{ElementWiseMiniOp, ElementWiseOp};
use tract_onnx::tract_core::ops::math::{Add, Max, Sub};
use tract_onnx::tract_core::ops::nn::DataFormat;
use tract_onnx::tract_core::ops::quant::{DequantizeLinearF32, QuantizeLinearU8};

use crate::conv::activation_after;
use crate::{constant_input, in_halves, Activation, Isa, Replacement};

/// `round(x · multiplier) + zero_point`, saturated to `0..=255`, of f32
/// values: ONNX QuantizeLinear to uint8, `multiplier` being 1/scale.
#[derive(Debug, Clone, PartialEq)]
pub struct QuantizeU8 {
    pub multiplier: f32,
    pub zero_point: u8,
    /// The values offset by −128 into int8 (each byte's sign bit
    /// flipped): tract's `OffsetU8asI8` after it, taken in.
    pub int8: bool,
    /// The instructions: AVX2 blocks at `avx2` and above, NEON on aarch64.
    pub isa: Isa,
}

impl Eq for QuantizeU8 {}

/// 1.5·2²³: for |x| < 2²², `x + ROUND` is x rounded to the nearest
/// integer, ties to even, plus ROUND (the sum lies where one ulp is 1), so
/// its bits minus ROUND's bits are that integer.
const ROUND: f32 = 12_582_912.0;

/// Beyond ±512 every zero point saturates; clamping there keeps `ROUND`
/// exact.
const LIMIT: f32 = 512.0;

impl QuantizeU8 {
    /// `bytes`, the values [`run`](Self::run) wrote, as the type this
    /// outputs: int8 where [`int8`](Self::int8).
    fn typed(&self, mut bytes: Tensor) -> Tensor {
        if self.int8 {
            // SAFETY: int8 has uint8's size, and every byte is an int8
            // value.
            unsafe { bytes.set_datum_type(i8::datum_type()) };
        }
        bytes
    }

    /// The byte xored into each value: the sign bit for int8.
    fn flip(&self) -> u8 {
        if self.int8 {
            0x80
        } else {
            0
        }
    }

    /// Quantizes `xs` into `ys` (same length; the bytes of int8 values if
    /// `int8`). NaN gives the zero point, as in tract.
    pub fn run(&self, xs: &[f32], ys: &mut [u8]) {
        #[cfg(target_arch = "aarch64")]
        let (xs, ys) = in_blocks(xs, ys, 16, |xs, ys| self.run_neon(xs, ys));
        #[cfg(target_arch = "x86_64")]
        let (xs, ys) = if self.isa.avx512() {
            // SAFETY: an `Isa` at avx512 or above exists only where the CPU
            // has AVX-512F (`Isa::new`).
            in_blocks(xs, ys, 16, |xs, ys| unsafe { self.run_avx512(xs, ys) })
        } else if self.isa.avx2() {
            // SAFETY: an `Isa` at avx2 or above exists only where the CPU
            // has AVX2 (`Isa::new`).
            in_blocks(xs, ys, 32, |xs, ys| unsafe { self.run_avx2(xs, ys) })
        } else {
            (xs, ys)
        };
        self.run_scalar(xs, ys);
    }

    /// Thirty-two values at a time in AVX2 registers: NaN masked to 0,
    /// clamped to ±`LIMIT`, `vcvtps2dq` rounding to nearest, ties to even
    /// (the default rounding mode), saturating packs to i16 and u8 around
    /// the zero point's saturating addition, and a permutation that undoes
    /// the packs' interleaving of 128-bit lanes: the scalar path's values.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(&self, xs: &[f32], ys: &mut [u8]) {
        use std::arch::x86_64::*;
        let multiplier = _mm256_set1_ps(self.multiplier);
        let (low, high) = (_mm256_set1_ps(-LIMIT), _mm256_set1_ps(LIMIT));
        let zero_point = _mm256_set1_epi16(i16::from(self.zero_point));
        let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
        let flip = _mm256_set1_epi8(self.flip() as i8);
        let round = |x: &[f32]| {
            // SAFETY: `x` holds 8 f32 (chunks of 32, split in four below).
            let v = _mm256_mul_ps(unsafe { _mm256_loadu_ps(x.as_ptr()) }, multiplier);
            let v = _mm256_and_ps(v, _mm256_cmp_ps::<_CMP_ORD_Q>(v, v));
            _mm256_cvtps_epi32(_mm256_max_ps(_mm256_min_ps(v, high), low))
        };
        for (x, y) in xs.chunks_exact(32).zip(ys.chunks_exact_mut(32)) {
            let first = _mm256_packs_epi32(round(&x[..8]), round(&x[8..16]));
            let second = _mm256_packs_epi32(round(&x[16..24]), round(&x[24..]));
            let first = _mm256_adds_epi16(first, zero_point);
            let second = _mm256_adds_epi16(second, zero_point);
            let bytes = _mm256_permutevar8x32_epi32(_mm256_packus_epi16(first, second), order);
            let bytes = _mm256_xor_si256(bytes, flip);
            // SAFETY: `y` holds 32 bytes.
            unsafe { _mm256_storeu_si256(y.as_mut_ptr().cast(), bytes) };
        }
    }

    /// Sixteen values at a time in AVX-512 registers
    /// ([`avx512::Quantizer`]).
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn run_avx512(&self, xs: &[f32], ys: &mut [u8]) {
        let quantizer = avx512::Quantizer::new(self);
        let (xs, ys) = (xs.as_chunks::<16>().0, ys.as_chunks_mut::<16>().0);
        for (x, y) in xs.iter().zip(ys) {
            quantizer.store(avx512::load(x), y);
        }
    }

    /// Sixteen values at a time in NEON registers: `fcvtns` rounds to
    /// nearest, ties to even, saturates, and turns NaN into 0; saturating
    /// narrowings to i16, the zero point added with saturation, and a
    /// saturating narrowing to u8 give the scalar path's values.
    #[cfg(target_arch = "aarch64")]
    fn run_neon(&self, xs: &[f32], ys: &mut [u8]) {
        use std::arch::aarch64::*;
        // SAFETY: NEON is part of every aarch64 target; each `x` holds 16
        // f32 and each `y` 16 bytes (chunks_exact).
        unsafe {
            let multiplier = vdupq_n_f32(self.multiplier);
            let zero_point = vdupq_n_s16(i16::from(self.zero_point));
            let flip = vdupq_n_u8(self.flip());
            let round = |v| vcvtnq_s32_f32(vmulq_f32(v, multiplier));
            for (x, y) in xs.chunks_exact(16).zip(ys.chunks_exact_mut(16)) {
                let v = vld1q_f32_x4(x.as_ptr());
                let low = vqmovn_high_s32(vqmovn_s32(round(v.0)), round(v.1));
                let high = vqmovn_high_s32(vqmovn_s32(round(v.2)), round(v.3));
                let low = vqaddq_s16(low, zero_point);
                let high = vqaddq_s16(high, zero_point);
                let bytes = vqmovun_high_s16(vqmovun_s16(low), high);
                vst1q_u8(y.as_mut_ptr(), veorq_u8(bytes, flip));
            }
        }
    }

    fn run_scalar(&self, xs: &[f32], ys: &mut [u8]) {
        let zero_point = i32::from(self.zero_point);
        let flip = self.flip();
        for (x, y) in xs.iter().zip(ys.iter_mut()) {
            let scaled = x * self.multiplier;
            let scaled = if scaled.is_nan() {
                0.0
            } else {
                scaled.clamp(-LIMIT, LIMIT)
            };
            // The sum's low mantissa bits are the rounded value, offset.
            let rounded = (scaled + ROUND).to_bits() as i32 - ROUND.to_bits() as i32;
            *y = (rounded + zero_point).clamp(0, 255) as u8 ^ flip;
        }
    }
}

impl ElementWiseMiniOp for QuantizeU8 {
    fn name(&self) -> String {
        "QuantizeU8".into()
    }

    fn output_type(&self, input_type: DatumType) -> Option<DatumType> {
        let output = if self.int8 {
            i8::datum_type()
        } else {
            u8::datum_type()
        };
        (input_type == f32::datum_type()).then_some(output)
    }

    fn eval_out_of_place(&self, t: &Tensor, _out_dt: Option<DatumType>) -> TractResult<Tensor> {
        Ok(self.typed(converted_in_halves::<f32, u8>(t, |xs, ys| {
            self.run(xs, ys)
        })?))
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "multiplier: {} zero_point: {}{} at {}",
            self.multiplier,
            self.zero_point,
            if self.int8 { " into int8" } else { "" },
            self.isa
        )])
    }
}

/// The tensor of `t`'s shape whose values `run(t's values, them)` writes
/// (every one).
fn converted<X: Datum, Y: Datum>(
    t: &Tensor,
    run: impl FnOnce(&[X], &mut [Y]) -> TractResult<()>,
) -> TractResult<Tensor> {
    // SAFETY: `run` writes every value of `out` (the callers' kernels
    // write one per input value).
    let mut out = unsafe { Tensor::uninitialized::<Y>(t.shape())? };
    let xs = t.try_as_plain_ram()?;
    let mut ys = out.try_as_plain_ram_mut()?;
    run(xs.as_slice::<X>()?, ys.as_slice_mut::<Y>()?)?;
    Ok(out)
}

/// [`converted`] of a value-by-value `run`, in two halves of whole
/// blocks of 64 values inside [`on_two_threads`](crate::on_two_threads)
/// ([`in_halves`]).
fn converted_in_halves<X: Datum, Y: Datum>(
    t: &Tensor,
    run: impl Fn(&[X], &mut [Y]) + Sync,
) -> TractResult<Tensor> {
    converted::<X, Y>(t, |xs, ys| {
        in_halves(ys, 64, |blocks, ys| {
            run(&xs[64 * blocks.start..][..ys.len()], ys);
            Ok(())
        })
    })
}

/// `vector(x, y)` on the whole blocks of `block` values of `xs` and
/// `ys` (the shorter's length); what is left of both after them.
#[cfg(any(target_arch = "aarch64", target_arch = "x86_64"))]
fn in_blocks<'a, X, Y>(
    xs: &'a [X],
    ys: &'a mut [Y],
    block: usize,
    vector: impl FnOnce(&[X], &mut [Y]),
) -> (&'a [X], &'a mut [Y]) {
    let whole = xs.len().min(ys.len()) / block * block;
    let (xs, tail_xs) = xs.split_at(whole);
    let (ys, tail_ys) = ys.split_at_mut(whole);
    vector(xs, ys);
    (tail_xs, tail_ys)
}

/// `activation((x − zero_point) · scale)` of uint8 values, as f32:
/// tract's `DequantizeLinearF32` of uint8 (every uint8-to-float border of
/// an int8 graph), which converts one value at a time on x86, and the
/// ReLU or PReLU that may follow it alone (the decoder's upsamplings: tract
/// takes two more passes over the floats); here eight at a time in AVX2:
/// widened, the zero point subtracted in i32, converted exactly,
/// multiplied once and activated as tract's operators compute it, tract's
/// values. Elsewhere the plain loop, which the compiler vectorises on
/// aarch64 (as it does tract's: a NEON version cost the same).
#[derive(Debug, Clone, PartialEq)]
pub struct DequantizeU8 {
    pub scale: f32,
    pub zero_point: i32,
    pub activation: Activation,
    /// The instructions: AVX2 at `avx2` and above.
    pub isa: Isa,
}

impl Eq for DequantizeU8 {}

impl DequantizeU8 {
    /// Where `node` of the decluttered `model` is tract's
    /// `DequantizeLinearF32` of uint8 whose output feeds only a ReLU or a
    /// PReLU of one slope: the dequantization with that activation, in
    /// place of the activation's last node.
    pub(crate) fn with_activation(
        model: &TypedModel,
        node: &TypedNode,
        isa: Isa,
    ) -> Option<Replacement<ElementWiseOp>> {
        let (op, input) = dequantization_of_uint8(model, node)?;
        let (activation, last) = activation_after(model, node)?;
        let kernel = DequantizeU8 {
            scale: op.scale,
            zero_point: op.zero_point,
            activation,
            isa,
        };
        Some(Replacement {
            op: ElementWiseOp(Box::new(kernel), None),
            inputs: tvec![input],
            replaced: OutletId::new(last, 0),
        })
    }

    /// Dequantizes `xs` into `ys` (same length).
    pub fn run(&self, xs: &[u8], ys: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        let (xs, ys) = if self.isa.avx512() {
            // SAFETY: an `Isa` at avx512 or above exists only where the CPU
            // has AVX-512F (`Isa::new`).
            in_blocks(xs, ys, 16, |xs, ys| unsafe { self.run_avx512(xs, ys) })
        } else if self.isa.avx2() {
            // SAFETY: an `Isa` at avx2 or above exists only where the CPU
            // has AVX2 (`Isa::new`).
            in_blocks(xs, ys, 8, |xs, ys| unsafe { self.run_avx2(xs, ys) })
        } else {
            (xs, ys)
        };
        for (x, y) in xs.iter().zip(ys.iter_mut()) {
            let value = (i32::from(*x) - self.zero_point) as f32 * self.scale;
            *y = self.activation.apply(value);
        }
    }

    /// Eight values at a time in AVX2 registers: one widening load each,
    /// the activation as [`Activation::apply`] computes it (no NaN comes
    /// of a uint8 value), one loop per activation.
    ///
    /// # Safety
    /// The CPU has AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_avx2(&self, xs: &[u8], ys: &mut [f32]) {
        use std::arch::x86_64::*;
        let (scale, zero_point) = (
            _mm256_set1_ps(self.scale),
            _mm256_set1_epi32(self.zero_point),
        );
        let zero = _mm256_setzero_ps();
        // SAFETY: the CPU has AVX2 (this function's contract).
        unsafe {
            match self.activation {
                Activation::None => dequantized_avx2(xs, ys, scale, zero_point, |v| v),
                Activation::Relu => {
                    dequantized_avx2(xs, ys, scale, zero_point, |v| _mm256_max_ps(v, zero))
                }
                Activation::PRelu { slope } => {
                    let slope = _mm256_set1_ps(slope);
                    dequantized_avx2(xs, ys, scale, zero_point, |v| {
                        let negative = _mm256_mul_ps(_mm256_min_ps(v, zero), slope);
                        _mm256_add_ps(_mm256_max_ps(v, zero), negative)
                    })
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
impl DequantizeU8 {
    /// Sixteen values at a time in AVX-512 registers, activated as in
    /// [`run_avx2`](Self::run_avx2).
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    unsafe fn run_avx512(&self, xs: &[u8], ys: &mut [f32]) {
        use std::arch::x86_64::*;
        let dequantizer = avx512::Dequantizer::new(self);
        let (xs, ys) = (xs.as_chunks::<16>().0, ys.as_chunks_mut::<16>().0);
        let zero = _mm512_setzero_ps();
        let store = |y: &mut [f32; 16], v| {
            // SAFETY: `y` is the 16 f32 stored.
            unsafe { _mm512_storeu_ps(y.as_mut_ptr(), v) }
        };
        match self.activation {
            Activation::None => {
                for (x, y) in xs.iter().zip(ys) {
                    store(y, dequantizer.of(x));
                }
            }
            Activation::Relu => {
                for (x, y) in xs.iter().zip(ys) {
                    store(y, _mm512_max_ps(dequantizer.of(x), zero));
                }
            }
            Activation::PRelu { slope } => {
                let slope = _mm512_set1_ps(slope);
                for (x, y) in xs.iter().zip(ys) {
                    let v = dequantizer.of(x);
                    let negative = _mm512_mul_ps(_mm512_min_ps(v, zero), slope);
                    store(y, _mm512_add_ps(_mm512_max_ps(v, zero), negative));
                }
            }
        }
    }
}

/// Where `node` of `model` is tract's `DequantizeLinearF32` of uint8: its
/// operator and its input.
fn dequantization_of_uint8<'m>(
    model: &'m TypedModel,
    node: &'m TypedNode,
) -> Option<(&'m DequantizeLinearF32, OutletId)> {
    let op = node.op_as::<DequantizeLinearF32>()?;
    let input = *node.inputs.first()?;
    (model.outlet_fact(input).ok()?.datum_type == u8::datum_type()).then_some((op, input))
}

/// [`DequantizeU8::run_avx2`]'s loop, `activate` applied to each vector of
/// eight dequantized values.
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn dequantized_avx2(
    xs: &[u8],
    ys: &mut [f32],
    scale: std::arch::x86_64::__m256,
    zero_point: std::arch::x86_64::__m256i,
    activate: impl Fn(std::arch::x86_64::__m256) -> std::arch::x86_64::__m256,
) {
    use std::arch::x86_64::*;
    for (x, y) in xs.chunks_exact(8).zip(ys.chunks_exact_mut(8)) {
        // SAFETY: `x` holds the 8 bytes loaded, `y` the 8 f32 stored.
        unsafe {
            let v = _mm256_cvtepu8_epi32(_mm_loadl_epi64(x.as_ptr().cast()));
            let v = _mm256_cvtepi32_ps(_mm256_sub_epi32(v, zero_point));
            _mm256_storeu_ps(y.as_mut_ptr(), activate(_mm256_mul_ps(v, scale)));
        }
    }
}

impl ElementWiseMiniOp for DequantizeU8 {
    fn name(&self) -> String {
        "DequantizeU8".into()
    }

    fn output_type(&self, input_type: DatumType) -> Option<DatumType> {
        (input_type == u8::datum_type()).then(f32::datum_type)
    }

    fn eval_out_of_place(&self, t: &Tensor, _out_dt: Option<DatumType>) -> TractResult<Tensor> {
        converted_in_halves::<u8, f32>(t, |xs, ys| self.run(xs, ys))
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "scale: {} zero_point: {} {:?} at {}",
            self.scale, self.zero_point, self.activation, self.isa
        )])
    }
}

/// `quantize(activation(dequantize(x) + addend))` of a uint8 tensor `x`
/// and an f32 `addend` of its shape or of one value per row (its last
/// axis of length 1): tract's `DequantizeLinearF32`, the `Add`, the ReLU
/// if there is one and the `QuantizeLinearU8` after it, four passes over
/// the values in float (the estimators' per-point features plus their
/// global feature, `2 x 256 x 512`), in one, a row's chunk at a time
/// through a buffer in cache: [`DequantizeU8`] and [`QuantizeU8`]'s
/// values, the sum and activation between them as tract computes them
/// (where tract's `Max` gives NaN, on aarch64, `Activation::apply` gives
/// zero: both quantize to the zero point).
#[derive(Debug, Clone, PartialEq)]
pub struct RequantizedSum {
    /// The dequantization of `x` (no activation of its own).
    pub dequantize: DequantizeU8,
    pub activation: Activation,
    pub quantize: QuantizeU8,
}

impl Eq for RequantizedSum {}

/// Values dequantized, summed and quantized at a time: a buffer of f32 in
/// the first level of cache.
const SUM_CHUNK: usize = 256;

/// Differences quantized at a time ([`SubRepeated`]): whole rows of the
/// export's 16 to 64 values, in a buffer in the first level of cache.
const QUANTIZED_CHUNK: usize = 1024;

impl RequantizedSum {
    /// Where `node` of the decluttered `model` is tract's `Add` of a
    /// `DequantizeLinearF32` of uint8 read nowhere else and of an f32
    /// addend of the sum's shape or of one value per row, followed (after
    /// a ReLU or PReLU of one slope read nowhere else, if there is one)
    /// by a `QuantizeLinearU8` alone: the kernel, reading the uint8 input
    /// and the addend, for the quantization's outlet.
    pub(crate) fn replacing(
        model: &TypedModel,
        node: &TypedNode,
        isa: Isa,
    ) -> Option<Replacement<Self>> {
        let add = node.op_as::<TypedBinOp>()?;
        let sum = &node.outputs.first()?.fact;
        let shape = sum.shape.as_concrete()?;
        if !add.0.is::<Add>() || add.1.is_some() || sum.datum_type != f32::datum_type() {
            return None;
        }
        let dequantized = |slot: usize| {
            let input = model.node(node.inputs.get(slot)?.node);
            let (op, x) = dequantization_of_uint8(model, input)?;
            (model.outlet_fact(x).ok()?.shape == sum.shape
                && input.outputs.first()?.successors.len() == 1)
                .then_some((slot, x, op))
        };
        let (slot, x, dequantize) = dequantized(0).or_else(|| dequantized(1))?;
        let addend = *node.inputs.get(1 - slot)?;
        let addend_fact = model.outlet_fact(addend).ok()?;
        let addend_shape = addend_fact.shape.as_concrete()?;
        let rows = shape.len().checked_sub(1)?;
        let fits = addend_shape.len() == shape.len()
            && addend_shape[..rows] == shape[..rows]
            && (addend_shape[rows] == shape[rows] || addend_shape[rows] == 1);
        if !fits || addend_fact.datum_type != f32::datum_type() {
            return None;
        }
        let (activation, last) =
            activation_after(model, node).unwrap_or((Activation::None, node.id));
        let [next] = model.node(last).outputs.first()?.successors.as_slice() else {
            return None;
        };
        let quantization = model.node(next.node);
        let quantize = quantization.op_as::<ElementWiseOp>()?;
        let q = quantize.0.downcast_ref::<QuantizeLinearU8>()?;
        if quantize.1.is_some_and(|dt| dt != u8::datum_type()) {
            return None;
        }
        Some(Replacement {
            op: RequantizedSum {
                dequantize: DequantizeU8 {
                    scale: dequantize.scale,
                    zero_point: dequantize.zero_point,
                    activation: Activation::None,
                    isa,
                },
                activation,
                quantize: QuantizeU8 {
                    multiplier: q.scale,
                    zero_point: q.zero_point,
                    int8: false,
                    isa,
                },
            },
            inputs: tvec![x, addend],
            replaced: OutletId::new(quantization.id, 0),
        })
    }

    /// The same, its bytes offset by −128 into int8 ([`QuantizeU8::int8`]).
    pub fn with_int8_output(&self) -> RequantizedSum {
        let mut op = self.clone();
        op.quantize.int8 = true;
        op
    }

    /// The requantized sums of `x` (uint8) and `addend` (f32, of `x`'s
    /// shape or with its last axis of length 1), into a new tensor of
    /// `x`'s shape: uint8, or int8 where [`QuantizeU8::int8`].
    pub fn run(&self, x: &Tensor, addend: &Tensor) -> TractResult<Tensor> {
        let shape = x.shape();
        let rows = shape.len().saturating_sub(1);
        let per_row = addend.shape().last() == Some(&1);
        ensure!(
            !shape.is_empty()
                && x.datum_type() == u8::datum_type()
                && addend.datum_type() == f32::datum_type()
                && addend.rank() == shape.len()
                && addend.shape()[..rows] == shape[..rows]
                && (per_row || addend.shape()[rows] == shape[rows]),
            "RequantizedSum: {:?} {:?} plus {:?} {:?}, wanted uint8 plus f32 of its shape \
             or one value per row",
            x.datum_type(),
            shape,
            addend.datum_type(),
            addend.shape()
        );
        let row = shape[rows];
        let addend = addend.try_as_plain_ram()?;
        let addend = addend.as_slice::<f32>()?;
        let out = converted::<u8, u8>(x, |xs, ys| {
            #[cfg(target_arch = "x86_64")]
            if self.quantize.isa.avx512() {
                // SAFETY: an `Isa` at avx512 or above exists only where the
                // CPU has AVX-512F (`Isa::new`).
                unsafe { self.run_avx512(xs, (addend, per_row), row, ys) };
                return Ok(());
            }
            match self.activation {
                Activation::None => self.chunks(xs, (addend, per_row), row, ys, |s| s),
                Activation::Relu => self.chunks(xs, (addend, per_row), row, ys, |s| s.max(0.0)),
                Activation::PRelu { slope } => self.chunks(xs, (addend, per_row), row, ys, |s| {
                    s.max(0.0) + slope * s.min(0.0)
                }),
            }
            Ok(())
        })?;
        Ok(self.quantize.typed(out))
    }
}

impl RequantizedSum {
    /// [`run`](Self::run)'s chunks of the rows of `xs` (`row` values
    /// each) into `ys`, with one value of `addend` per row (`per_row`) or
    /// a value per value, `activate` applied to each sum (as
    /// [`Activation::apply`]), in a loop of its own for each activation
    /// (so that the compiler vectorises it).
    #[inline(always)]
    fn chunks(
        &self,
        xs: &[u8],
        (addend, per_row): (&[f32], bool),
        row: usize,
        ys: &mut [u8],
        activate: impl Fn(f32) -> f32,
    ) {
        let mut sums = [0f32; SUM_CHUNK];
        for (r, (xs, ys)) in xs.chunks(row).zip(ys.chunks_mut(row)).enumerate() {
            for (c, (xs, ys)) in xs
                .chunks(SUM_CHUNK)
                .zip(ys.chunks_mut(SUM_CHUNK))
                .enumerate()
            {
                let sums = &mut sums[..xs.len()];
                self.dequantize.run(xs, sums);
                if per_row {
                    let a = addend[r];
                    sums.iter_mut().for_each(|s| *s = activate(*s + a));
                } else {
                    let addend = &addend[r * row + c * SUM_CHUNK..][..sums.len()];
                    for (s, a) in sums.iter_mut().zip(addend) {
                        *s = activate(*s + a);
                    }
                }
                self.quantize.run(sums, ys);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
impl RequantizedSum {
    /// [`run`](Self::run)'s values in AVX-512 registers, sixteen at a
    /// time from the uint8 input to the quantized bytes; one loop per
    /// activation.
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    unsafe fn run_avx512(&self, xs: &[u8], addend: (&[f32], bool), row: usize, ys: &mut [u8]) {
        use std::arch::x86_64::*;
        let zero = _mm512_setzero_ps();
        match self.activation {
            Activation::None => self.rows_avx512(xs, addend, row, ys, |v| v),
            Activation::Relu => self.rows_avx512(xs, addend, row, ys, |v| _mm512_max_ps(v, zero)),
            Activation::PRelu { slope } => {
                let slope = _mm512_set1_ps(slope);
                self.rows_avx512(xs, addend, row, ys, |v| {
                    let negative = _mm512_mul_ps(_mm512_min_ps(v, zero), slope);
                    _mm512_add_ps(_mm512_max_ps(v, zero), negative)
                })
            }
        }
    }

    /// [`run_avx512`](Self::run_avx512) for one activation, `activate` on
    /// sixteen sums: rows of `row` values where the addend has one value
    /// per row, else all values as one row; each row's tail of fewer than
    /// sixteen through copies padded to sixteen.
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn rows_avx512(
        &self,
        xs: &[u8],
        (addend, per_row): (&[f32], bool),
        row: usize,
        ys: &mut [u8],
        activate: impl Fn(std::arch::x86_64::__m512) -> std::arch::x86_64::__m512,
    ) {
        use std::arch::x86_64::*;
        let dequantizer = avx512::Dequantizer::new(&self.dequantize);
        let quantizer = avx512::Quantizer::new(&self.quantize);
        let row = if per_row { row } else { xs.len() };
        for (r, (xs, ys)) in xs.chunks(row).zip(ys.chunks_mut(row)).enumerate() {
            let (blocks, tail) = xs.as_chunks::<16>();
            let (outputs, tail_outputs) = ys.as_chunks_mut::<16>();
            let row_addend = if per_row { &addend[r..=r] } else { addend };
            let one = _mm512_set1_ps(row_addend[0]);
            let (addend_blocks, addend_tail) = row_addend.as_chunks::<16>();
            let sum = |x: &[u8; 16], a: Option<&[f32; 16]>, y: &mut [u8; 16]| {
                let a = a.map_or(one, |a| avx512::load(a));
                quantizer.store(activate(_mm512_add_ps(dequantizer.of(x), a)), y);
            };
            for (i, (x, y)) in blocks.iter().zip(outputs.iter_mut()).enumerate() {
                sum(x, (!per_row).then(|| &addend_blocks[i]), y);
            }
            if !tail.is_empty() {
                let (mut x, mut a, mut y) = ([0u8; 16], [0f32; 16], [0u8; 16]);
                x[..tail.len()].copy_from_slice(tail);
                if !per_row {
                    a[..tail.len()].copy_from_slice(addend_tail);
                }
                sum(&x, (!per_row).then_some(&a), &mut y);
                tail_outputs.copy_from_slice(&y[..tail.len()]);
            }
        }
    }
}

impl Op for RequantizedSum {
    fn name(&self) -> StaticName {
        "RequantizedSum".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let mut info = self.dequantize.info()?;
        info.push(format!("plus the addend, {:?}", self.activation));
        info.extend(self.quantize.info()?);
        Ok(info)
    }

    op_as_typed_op!();
}

eval_by_run_of_two!(RequantizedSum);

impl TypedOp for RequantizedSum {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let x = inputs.first().context("RequantizedSum: no input")?;
        let output = self
            .quantize
            .output_type(f32::datum_type())
            .context("RequantizedSum: no output type")?;
        Ok(tvec!(output.fact(x.shape.clone())))
    }

    as_op!();
}

/// The conversions' blocks of sixteen values in AVX-512 registers: the
/// values of [`DequantizeU8::run`] and [`QuantizeU8::run`]'s scalar paths
/// (for the quantization NaN masked to 0, clamped to ±`LIMIT`, one
/// rounding `vcvtps2dq` to nearest, ties to even, the zero point added, a
/// maximum with zero and `vpmovusdb`'s unsigned saturation to a byte).
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{DequantizeU8, QuantizeU8, LIMIT};

    /// The 16 f32 of `x`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(super) fn load(x: &[f32; 16]) -> __m512 {
        // SAFETY: `x` is the 16 f32 loaded.
        unsafe { _mm512_loadu_ps(x.as_ptr()) }
    }

    /// A [`DequantizeU8`]'s constants in registers (its activation apart).
    #[derive(Clone, Copy)]
    pub(super) struct Dequantizer {
        scale: __m512,
        zero_point: __m512i,
    }

    impl Dequantizer {
        #[target_feature(enable = "avx512f")]
        pub(super) fn new(op: &DequantizeU8) -> Dequantizer {
            Dequantizer {
                scale: _mm512_set1_ps(op.scale),
                zero_point: _mm512_set1_epi32(op.zero_point),
            }
        }

        /// The 16 bytes of `x`, dequantized.
        #[target_feature(enable = "avx512f")]
        #[inline]
        pub(super) fn of(self, x: &[u8; 16]) -> __m512 {
            // SAFETY: `x` is the 16 bytes loaded.
            let v = _mm512_cvtepu8_epi32(unsafe { _mm_loadu_si128(x.as_ptr().cast()) });
            _mm512_mul_ps(
                _mm512_cvtepi32_ps(_mm512_sub_epi32(v, self.zero_point)),
                self.scale,
            )
        }
    }

    /// A [`QuantizeU8`]'s constants in registers.
    #[derive(Clone, Copy)]
    pub(super) struct Quantizer {
        multiplier: __m512,
        zero_point: __m512i,
        flip: __m128i,
    }

    impl Quantizer {
        #[target_feature(enable = "avx512f")]
        pub(super) fn new(op: &QuantizeU8) -> Quantizer {
            Quantizer {
                multiplier: _mm512_set1_ps(op.multiplier),
                zero_point: _mm512_set1_epi32(i32::from(op.zero_point)),
                flip: _mm_set1_epi8(op.flip() as i8),
            }
        }

        /// The 16 values of `v`, quantized, into `y`.
        #[target_feature(enable = "avx512f")]
        #[inline]
        pub(super) fn store(self, v: __m512, y: &mut [u8; 16]) {
            let v = _mm512_mul_ps(v, self.multiplier);
            let v = _mm512_maskz_mov_ps(_mm512_cmp_ps_mask::<_CMP_ORD_Q>(v, v), v);
            let v = _mm512_max_ps(
                _mm512_min_ps(v, _mm512_set1_ps(LIMIT)),
                _mm512_set1_ps(-LIMIT),
            );
            let v = _mm512_add_epi32(_mm512_cvtps_epi32(v), self.zero_point);
            let bytes = _mm512_cvtusepi32_epi8(_mm512_max_epi32(v, _mm512_setzero_si512()));
            // SAFETY: `y` is the 16 bytes stored.
            unsafe { _mm_storeu_si128(y.as_mut_ptr().cast(), _mm_xor_si128(bytes, self.flip)) }
        }
    }
}

/// The maximum over the last axis of a tensor, that axis kept with length
/// 1: tract's `OptMaxPool` of an NCHW tensor whose window is its whole
/// width, with no padding, dilation or index output. f32, u8 and i8.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct MaxOverLastAxis;

/// The maxima of consecutive rows of `k` values, as tract computes them:
/// from the type's lowest value, a value replaces the running maximum only
/// when greater (so NaN never does). Eight running maxima per row, for
/// vector registers, then the greatest of them. For floats; integers take
/// [`integer_row_maxima`].
fn row_maxima<T: Copy + PartialOrd>(xs: &[T], k: usize, lowest: T, ys: &mut [T]) {
    const LANES: usize = 8;
    for (row, y) in xs.chunks_exact(k).zip(ys.iter_mut()) {
        let mut lanes = [lowest; LANES];
        let mut chunks = row.chunks_exact(LANES);
        for chunk in &mut chunks {
            for (lane, &v) in lanes.iter_mut().zip(chunk) {
                if v > *lane {
                    *lane = v;
                }
            }
        }
        let mut max = lowest;
        for &v in lanes.iter().chain(chunks.remainder()) {
            if v > max {
                max = v;
            }
        }
        *y = max;
    }
}

/// [`row_maxima`] for integers, where the maximum is a plain `max` that
/// the compiler turns into vector maxima and one horizontal maximum per
/// row (`umaxv` on aarch64) when the row length is a constant: rows of 8,
/// 16, 32 and 64 (the export's neighbour counts) get their own copy.
fn integer_row_maxima<T: Copy + Ord>(xs: &[T], k: usize, lowest: T, ys: &mut [T]) {
    fn rows<T: Copy + Ord, const K: usize>(xs: &[T], lowest: T, ys: &mut [T]) {
        for (row, y) in xs.as_chunks::<K>().0.iter().zip(ys.iter_mut()) {
            *y = row.iter().copied().fold(lowest, T::max);
        }
    }
    match k {
        8 => rows::<T, 8>(xs, lowest, ys),
        16 => rows::<T, 16>(xs, lowest, ys),
        32 => rows::<T, 32>(xs, lowest, ys),
        64 => rows::<T, 64>(xs, lowest, ys),
        _ => {
            for (row, y) in xs.chunks_exact(k).zip(ys.iter_mut()) {
                *y = row.iter().copied().fold(lowest, T::max);
            }
        }
    }
}

impl MaxOverLastAxis {
    /// `input`'s maxima over its last axis.
    pub fn run(&self, input: &Tensor) -> TractResult<Tensor> {
        let shape = input.shape();
        let (&k, outer) = shape
            .split_last()
            .context("MaxOverLastAxis: a scalar has no last axis")?;
        ensure!(k > 0, "MaxOverLastAxis: empty last axis in {shape:?}");
        let mut out_shape: TVec<usize> = outer.into();
        out_shape.push(1);
        let mut out = Tensor::zero_dt(input.datum_type(), &out_shape)?;
        let xs = input.try_as_plain_ram()?;
        let mut ys = out.try_as_plain_ram_mut()?;
        match input.datum_type() {
            DatumType::F32 => row_maxima(xs.as_slice()?, k, f32::MIN, ys.as_slice_mut()?),
            DatumType::U8 => integer_row_maxima(xs.as_slice()?, k, u8::MIN, ys.as_slice_mut()?),
            DatumType::I8 => integer_row_maxima(xs.as_slice()?, k, i8::MIN, ys.as_slice_mut()?),
            dt => bail!("MaxOverLastAxis: no kernel for {dt:?}"),
        }
        Ok(out)
    }

    /// The max pool this replaces, before tract optimises it into an
    /// `OptMaxPool`: `channels` channels, a (1, `k`) window and stride
    /// over an input whose last axis is `k` long (what the export writes).
    pub fn tract_pool(channels: usize, k: usize) -> MaxPool {
        let pool_spec = PoolSpec {
            data_format: DataFormat::NCHW,
            kernel_shape: tvec![1, k],
            padding: PaddingSpec::Valid,
            dilations: None,
            strides: Some(tvec![1, k]),
            input_channels: channels,
            output_channels: channels,
        };
        MaxPool {
            pool_spec,
            with_index_outputs: None,
        }
    }

    /// Whether `pool`, on `input`, is a maximum over the whole last axis
    /// of a type [`run`](Self::run) has a kernel for.
    pub(crate) fn replaces(pool: &OptMaxPool, input: &TypedFact) -> bool {
        let Some(shape) = input.shape.as_concrete() else {
            return false;
        };
        let spec = &pool.pool_spec;
        let ones = |v: &Option<TVec<usize>>| v.as_ref().is_none_or(|v| v.iter().all(|&d| d == 1));
        matches!(
            input.datum_type,
            DatumType::F32 | DatumType::U8 | DatumType::I8
        ) && pool.with_index_outputs.is_none()
            && spec.data_format == DataFormat::NCHW
            && shape.len() == 4
            && matches!(spec.padding, PaddingSpec::Valid)
            && ones(&spec.dilations)
            && spec.kernel_shape.len() == 2
            && spec.kernel_shape[0] == 1
            && Some(&spec.kernel_shape[1]) == shape.last()
            && spec
                .strides
                .as_ref()
                .is_none_or(|s| s.len() == 2 && s[0] == 1)
    }
}

impl Op for MaxOverLastAxis {
    fn name(&self) -> StaticName {
        "MaxOverLastAxis".into()
    }

    op_as_typed_op!();
}

eval_by_run!(MaxOverLastAxis);

impl TypedOp for MaxOverLastAxis {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let input = inputs.first().context("MaxOverLastAxis: no input")?;
        let mut shape = input.shape.to_tvec();
        let last = shape
            .last_mut()
            .context("MaxOverLastAxis: a scalar has no last axis")?;
        *last = 1.to_dim();
        Ok(tvec!(input.datum_type.fact(shape)))
    }

    as_op!();
}

/// `a − b` of f32 tensors where `b` has `a`'s shape but for one axis of
/// length 1, repeated along `a`'s: the rows of `a` after that axis minus
/// the one row of `b`, for every index before it; through a ReLU where
/// tract's `Max` with zero follows (PointNet++'s first layer of each
/// grouping, after the first-layer rewrite: left to tract, 9 passes of
/// their own), and quantized where a `QuantizeLinearU8` reads it alone
/// (the int8 graph's: a row at a time through a buffer in cache, in
/// place of a pass of its own over the floats).
#[derive(Debug, Clone, PartialEq)]
pub struct SubRepeated {
    /// The axis `b` is repeated along.
    pub axis: usize,
    /// Whether the differences go through a ReLU.
    pub relu: bool,
    /// The quantization of the differences, if they are quantized.
    pub quantize: Option<QuantizeU8>,
}

impl Eq for SubRepeated {}

impl SubRepeated {
    /// `a − b`, `b` of length 1 on [`axis`](Self::axis) and otherwise of
    /// `a`'s shape, into a new tensor of `a`'s shape: f32, or the bytes of
    /// [`quantize`](Self::quantize).
    pub fn run(&self, a: &Tensor, b: &Tensor) -> TractResult<Tensor> {
        let (shape, axis) = (a.shape(), self.axis);
        ensure!(
            axis < shape.len()
                && b.rank() == shape.len()
                && b.shape()
                    .iter()
                    .enumerate()
                    .all(|(i, &d)| d == if i == axis { 1 } else { shape[i] }),
            "SubRepeated: {:?} minus {:?} repeated on axis {axis}",
            shape,
            b.shape()
        );
        let row: usize = shape[axis + 1..].iter().product();
        let (xs, ys) = (a.try_as_plain_ram()?, b.try_as_plain_ram()?);
        let (xs, ys) = (xs.as_slice::<f32>()?, ys.as_slice::<f32>()?);
        if self.relu {
            self.differences(xs, ys, shape, row, |x, y| relu(x - y))
        } else {
            self.differences(xs, ys, shape, row, |x, y| x - y)
        }
    }

    /// [`run`](Self::run) for one `difference` of a value of `a` and one
    /// of `b`.
    #[inline(always)]
    fn differences(
        &self,
        xs: &[f32],
        ys: &[f32],
        shape: &[usize],
        row: usize,
        difference: impl Fn(f32, f32) -> f32 + Sync,
    ) -> TractResult<Tensor> {
        let Some(quantize) = &self.quantize else {
            return self.blocks(xs, ys, shape, row, |xs, y, zs: &mut [f32]| {
                for (x, z) in xs.chunks_exact(row).zip(zs.chunks_exact_mut(row)) {
                    for ((x, y), z) in x.iter().zip(y).zip(z) {
                        *z = difference(*x, *y);
                    }
                }
            });
        };
        // As many whole rows at a time through the buffer as fit in it, or
        // a longer row's chunks.
        let rows = (QUANTIZED_CHUNK / row.max(1)).max(1);
        let out = self.blocks(xs, ys, shape, row, |xs, y, zs: &mut [u8]| {
            #[cfg(target_arch = "x86_64")]
            if quantize.isa.avx512() && row.is_multiple_of(16) {
                // SAFETY: an `Isa` at avx512 or above exists only where the
                // CPU has AVX-512F (`Isa::new`).
                unsafe { self.quantized_avx512(quantize, xs, y, zs) };
                return;
            }
            let mut buffer = [0f32; QUANTIZED_CHUNK];
            let mut quantized = |xs: &[f32], y: &[f32], zs: &mut [u8]| {
                let differences = &mut buffer[..xs.len()];
                for (x, d) in xs.chunks(y.len()).zip(differences.chunks_mut(y.len())) {
                    for ((x, y), d) in x.iter().zip(y).zip(d) {
                        *d = difference(*x, *y);
                    }
                }
                quantize.run(differences, zs);
            };
            if row <= QUANTIZED_CHUNK {
                for (xs, zs) in xs.chunks(rows * row).zip(zs.chunks_mut(rows * row)) {
                    quantized(xs, y, zs);
                }
                return;
            }
            for (xs, zs) in xs.chunks(row).zip(zs.chunks_mut(row)) {
                let chunks = xs.chunks(QUANTIZED_CHUNK).zip(y.chunks(QUANTIZED_CHUNK));
                for ((xs, y), zs) in chunks.zip(zs.chunks_mut(QUANTIZED_CHUNK)) {
                    quantized(xs, y, zs);
                }
            }
        })?;
        Ok(quantize.typed(out))
    }

    /// One block's rows `xs` minus `y` (rows of a multiple of sixteen
    /// values), through the ReLU if there is one (`vmaxps` with zero: zero
    /// for NaN, as tract's `Max` on x86), quantized into `zs`, sixteen
    /// values a register ([`avx512::Quantizer`]).
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn quantized_avx512(&self, quantize: &QuantizeU8, xs: &[f32], y: &[f32], zs: &mut [u8]) {
        use std::arch::x86_64::*;
        let quantizer = avx512::Quantizer::new(quantize);
        let y = y.as_chunks::<16>().0;
        let rows = xs
            .chunks_exact(16 * y.len())
            .zip(zs.chunks_exact_mut(16 * y.len()));
        let zero = _mm512_setzero_ps();
        for (x, z) in rows {
            let values = x.as_chunks::<16>().0.iter().zip(y);
            let values = values.zip(z.as_chunks_mut::<16>().0);
            if self.relu {
                for ((x, y), z) in values {
                    let d = _mm512_sub_ps(avx512::load(x), avx512::load(y));
                    quantizer.store(_mm512_max_ps(d, zero), z);
                }
            } else {
                for ((x, y), z) in values {
                    quantizer.store(_mm512_sub_ps(avx512::load(x), avx512::load(y)), z);
                }
            }
        }
    }

    /// The tensor of `shape` whose blocks `write(a's rows, b's row, its
    /// rows)` writes, each `shape[axis]` rows of `row` values of `a`
    /// (`xs`) and one of `b` (`ys`), in two halves of whole blocks on two
    /// threads ([`in_halves`]).
    fn blocks<T: Datum>(
        &self,
        xs: &[f32],
        ys: &[f32],
        shape: &[usize],
        row: usize,
        write: impl Fn(&[f32], &[f32], &mut [T]) + Sync,
    ) -> TractResult<Tensor> {
        let block = row * shape[self.axis];
        // SAFETY: every value is written before it is read: the blocks
        // below write every value (`a` is whole blocks of `repeats` rows,
        // `b` one row per block).
        let mut out = unsafe { Tensor::uninitialized::<T>(shape)? };
        if block == 0 {
            return Ok(out);
        }
        let mut zs = out.try_as_plain_ram_mut()?;
        let zs = zs.as_slice_mut::<T>()?;
        in_halves(zs, block, |blocks, zs| {
            let xs = &xs[blocks.start * block..blocks.end * block];
            let ys = &ys[blocks.start * row..blocks.end * row];
            for ((xs, zs), y) in xs
                .chunks_exact(block)
                .zip(zs.chunks_exact_mut(block))
                .zip(ys.chunks_exact(row))
            {
                write(xs, y, zs);
            }
            Ok(())
        })?;
        Ok(out)
    }

    /// Where `node` of a decluttered `model` is tract's `QuantizeLinearU8`
    /// of f32 and the one consumer of a [`SubRepeated`] without a
    /// quantization (the one [`with_relu`](Self::with_relu) put there):
    /// the kernel with the quantization, for its outlet.
    pub(crate) fn quantized(
        model: &TypedModel,
        node: &TypedNode,
        isa: Isa,
    ) -> Option<Replacement<Self>> {
        let quantize = node.op_as::<ElementWiseOp>()?;
        let q = quantize.0.downcast_ref::<QuantizeLinearU8>()?;
        let sub_node = model.node(node.inputs.first()?.node);
        let sub = sub_node.op_as::<SubRepeated>()?;
        let single = sub_node.outputs.first()?.successors.len() == 1;
        (single && sub.quantize.is_none() && quantize.1.is_none_or(|dt| dt == u8::datum_type()))
            .then(|| Replacement {
                op: SubRepeated {
                    quantize: Some(QuantizeU8 {
                        multiplier: q.scale,
                        zero_point: q.zero_point,
                        int8: false,
                        isa,
                    }),
                    ..sub.clone()
                },
                inputs: sub_node.inputs.iter().copied().collect(),
                replaced: OutletId::new(node.id, 0),
            })
    }

    /// The same, its bytes offset by −128 into int8 ([`QuantizeU8::int8`]);
    /// none without a quantization.
    pub fn with_int8_output(&self) -> Option<SubRepeated> {
        let mut op = self.clone();
        op.quantize.as_mut()?.int8 = true;
        Some(op)
    }

    /// The kernel for tract's `op` on `a` and `b`, if it is a `Sub` of
    /// f32 with `b` repeated along one axis of `a`.
    pub(crate) fn replacing(op: &TypedBinOp, a: &TypedFact, b: &TypedFact) -> Option<Self> {
        let f32_only = a.datum_type == DatumType::F32
            && b.datum_type == DatumType::F32
            && op.1.is_none_or(|dt| dt == DatumType::F32);
        let (a, b) = (a.shape.as_concrete()?, b.shape.as_concrete()?);
        if !op.0.is::<Sub>() || !f32_only || a.len() != b.len() {
            return None;
        }
        let mut differing = (0..a.len()).filter(|&i| a[i] != b[i]);
        let axis = differing.next()?;
        (differing.next().is_none() && b[axis] == 1).then_some(SubRepeated {
            axis,
            relu: false,
            quantize: None,
        })
    }

    /// Where `node` of a decluttered `model` is tract's `Max` of a
    /// constant zero (of length 1 on every axis) and a `Sub` read nowhere
    /// else that [`replacing`](Self::replacing) takes: the kernel with
    /// its ReLU, reading the `Sub`'s inputs, for the `Max`'s outlet.
    pub(crate) fn with_relu(model: &TypedModel, node: &TypedNode) -> Option<Replacement<Self>> {
        let max = node.op_as::<TypedBinOp>().filter(|op| op.0.is::<Max>())?;
        let (slot, (shape, values)) =
            (0..2).find_map(|slot| Some((slot, constant_input::<f32>(model, node, 1 - slot)?)))?;
        let sub_node = model.node(node.inputs.get(slot)?.node);
        let sub = sub_node.op_as::<TypedBinOp>()?;
        let (a, b) = (
            model.outlet_fact(*sub_node.inputs.first()?).ok()?,
            model.outlet_fact(*sub_node.inputs.get(1)?).ok()?,
        );
        let op = SubRepeated::replacing(sub, a, b)?;
        let single = sub_node.outputs.first()?.successors.len() == 1;
        let output = &node.outputs.first()?.fact;
        (single
            && max.1.is_none()
            && values == [0.0]
            && shape.iter().all(|&d| d == 1)
            && output.shape == a.shape
            && output.datum_type == f32::datum_type())
        .then(|| Replacement {
            op: SubRepeated { relu: true, ..op },
            inputs: sub_node.inputs.iter().copied().collect(),
            replaced: OutletId::new(node.id, 0),
        })
    }
}

/// tract's `Max` of `x` with zero on this CPU: a NaN gives zero on x86
/// (`maxps` returns its second operand), stays NaN on aarch64 (`fmax`).
fn relu(x: f32) -> f32 {
    if cfg!(target_arch = "aarch64") && x.is_nan() {
        x
    } else {
        x.max(0.0)
    }
}

impl Op for SubRepeated {
    fn name(&self) -> StaticName {
        "SubRepeated".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let relu = if self.relu { ", then ReLU" } else { "" };
        let mut info = vec![format!("axis: {}{relu}", self.axis)];
        if let Some(q) = &self.quantize {
            info.extend(q.info()?);
        }
        Ok(info)
    }

    op_as_typed_op!();
}

eval_by_run_of_two!(SubRepeated);

impl TypedOp for SubRepeated {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let a = inputs.first().context("SubRepeated: no input")?;
        let output = match &self.quantize {
            Some(q) => q
                .output_type(f32::datum_type())
                .context("SubRepeated: no output type")?,
            None => f32::datum_type(),
        };
        Ok(tvec!(output.fact(a.shape.clone())))
    }

    as_op!();
}

/// The mean of an f32 tensor over one axis, kept with length 1: tract's
/// `Reduce<Mean>` of one axis, which for any axis but the first walks an
/// ndarray view per output. Here the rows along the axis are summed into the output,
/// each row a vector addition, or (the last axis) each row into eight
/// partial sums; then times outputs / inputs, as tract scales them.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct MeanOverAxis {
    /// The axis the mean is over.
    pub axis: usize,
}

impl MeanOverAxis {
    /// The mean of `x` over [`axis`](Self::axis), into a new tensor of
    /// `x`'s shape with that axis of length 1.
    pub fn run(&self, x: &Tensor) -> TractResult<Tensor> {
        let shape = x.shape();
        ensure!(
            self.axis < shape.len() && x.datum_type() == f32::datum_type(),
            "MeanOverAxis: {:?} of {shape:?}, wanted f32 with an axis {}",
            x.datum_type(),
            self.axis
        );
        let mut output_shape: TVec<usize> = shape.into();
        output_shape[self.axis] = 1;
        let mut out = Tensor::zero::<f32>(&output_shape)?;
        let (length, inner) = (
            shape[self.axis],
            shape[self.axis + 1..].iter().product::<usize>(),
        );
        if out.len() == 0 || length == 0 {
            return Ok(out);
        }
        let xs = x.try_as_plain_ram()?;
        let xs = xs.as_slice::<f32>()?;
        let mut ys = out.try_as_plain_ram_mut()?;
        let ys = ys.as_slice_mut::<f32>()?;
        for (xs, ys) in xs
            .chunks_exact(length * inner)
            .zip(ys.chunks_exact_mut(inner))
        {
            if inner == 1 {
                const LANES: usize = 8;
                let mut lanes = [0.0f32; LANES];
                let mut chunks = xs.chunks_exact(LANES);
                for chunk in &mut chunks {
                    for (lane, x) in lanes.iter_mut().zip(chunk) {
                        *lane += x;
                    }
                }
                ys[0] = lanes.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>();
            } else {
                for row in xs.chunks_exact(inner) {
                    for (y, x) in ys.iter_mut().zip(row) {
                        *y += x;
                    }
                }
            }
        }
        let scale = out.len() as f32 / x.len() as f32;
        let mut ys = out.try_as_plain_ram_mut()?;
        for y in ys.as_slice_mut::<f32>()? {
            *y *= scale;
        }
        Ok(out)
    }
}

impl Op for MeanOverAxis {
    fn name(&self) -> StaticName {
        "MeanOverAxis".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("axis: {}", self.axis)])
    }

    op_as_typed_op!();
}

eval_by_run!(MeanOverAxis);

impl TypedOp for MeanOverAxis {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let x = inputs.first().context("MeanOverAxis: no input")?;
        let mut shape = x.shape.clone();
        ensure!(
            self.axis < shape.len(),
            "MeanOverAxis: axis {} of {shape:?}",
            self.axis
        );
        shape.set(self.axis, 1.to_dim());
        Ok(tvec!(f32::fact(shape)))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-derived: the lanes and the remainder both count, NaN never
    /// wins, an all-NaN row gives the lowest value.
    #[test]
    fn row_maxima_by_hand() {
        let mut xs = vec![0f32; 30];
        // k = 10: eight lanes, then a remainder of two.
        xs[9] = 4.0; // row 0, in the remainder
        xs[10] = 2.0; // row 1, lanes 0 to 2
        xs[11] = 5.0;
        xs[12] = f32::NAN;
        xs[20..30].fill(f32::NAN);
        let mut ys = [0f32; 3];
        row_maxima(&xs, 10, f32::MIN, &mut ys);
        assert_eq!(ys, [4.0, 5.0, f32::MIN]);
    }
}
