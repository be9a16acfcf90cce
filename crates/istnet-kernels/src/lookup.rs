//! Concatenations of uint8 tensors, each value through its input's table
//! of 256 bytes: [`TableConcat`].
//!
//! The int8 graph's estimators concatenate per-point features from
//! several products (uint8, each with its own scale) and quantize the
//! concatenation for the next product: tract dequantizes each input to
//! f32 ([`DequantizeU8`]), concatenates the floats and quantizes them
//! again ([`QuantizeU8`]), three passes over four bytes a value. A uint8
//! value has 256 possible values, so each input's dequantization and the
//! quantization after the concatenation are one table of 256 bytes,
//! made by running those two operators on every byte: the same bytes by
//! construction, in one pass over one byte a value. With AVX-512 VBMI a
//! table is four registers, and 64 values are two two-register byte
//! permutations and a blend on their top bits; with NEON 16 values are
//! four four-register table lookups (an index past a lookup's 64 bytes
//! gives 0) or-ed together.

use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::TypedConcat;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::{as_op, op_as_typed_op};

use crate::{DequantizeU8, Isa, QuantizeU8};

/// The concatenation along `axis` of uint8 tensors, input i's values
/// through `tables[i]`, as uint8 or (`int8`) as int8 bytes.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct TableConcat {
    axis: usize,
    tables: Vec<[u8; 256]>,
    int8: bool,
    /// The instructions of its lookups.
    isa: Isa,
}

impl TableConcat {
    /// `quantize(concat(dequantize_0(x_0), ..))` as tables, where `isa`
    /// has vector lookups (AVX-512 VBMI, NEON); `None` elsewhere, where
    /// byte-by-byte lookups would not beat the three vector passes.
    pub fn new(
        axis: usize,
        dequantizations: &[&DequantizeU8],
        quantization: &QuantizeU8,
        isa: Isa,
    ) -> Option<TableConcat> {
        if !(isa.avx512_vbmi() || isa.neon()) || dequantizations.is_empty() {
            return None;
        }
        let bytes: Vec<u8> = (0..=255).collect();
        let tables = dequantizations
            .iter()
            .map(|dequantization| {
                let mut values = [0f32; 256];
                dequantization.run(&bytes, &mut values);
                let mut table = [0u8; 256];
                quantization.run(&values, &mut table);
                table
            })
            .collect();
        Some(TableConcat {
            axis,
            tables,
            int8: quantization.int8,
            isa,
        })
    }

    /// The concatenation of `inputs` (uint8, of the same shape but on
    /// `axis`, one per table) through the tables.
    pub fn run(&self, inputs: &[&Tensor]) -> TractResult<Tensor> {
        ensure!(
            inputs.len() == self.tables.len(),
            "TableConcat: {} inputs for {} tables",
            inputs.len(),
            self.tables.len()
        );
        let first = inputs.first().context("TableConcat: no input")?;
        let mut shape: TVec<usize> = first.shape().into();
        ensure!(
            self.axis < shape.len(),
            "TableConcat: axis {} of an input of {:?}",
            self.axis,
            shape
        );
        shape[self.axis] = 0;
        for input in inputs {
            let same = input.rank() == shape.len()
                && input.datum_type() == u8::datum_type()
                && (0..shape.len()).all(|a| a == self.axis || input.shape()[a] == shape[a]);
            ensure!(
                same,
                "TableConcat: input {:?} of {:?}, wanted uint8 of {:?} but on axis {}",
                input.datum_type(),
                input.shape(),
                first.shape(),
                self.axis
            );
            shape[self.axis] += input.shape()[self.axis];
        }
        let inner: usize = shape[self.axis + 1..].iter().product();
        let row = shape[self.axis] * inner;
        // SAFETY: every byte is written below: each outer index's row is
        // the inputs' blocks, which together cover it.
        let mut output = unsafe { Tensor::uninitialized::<u8>(&shape)? };
        let mut ys = output.try_as_plain_ram_mut()?;
        let ys = ys.as_slice_mut::<u8>()?;
        let mut start = 0;
        for (input, table) in inputs.iter().zip(&self.tables) {
            let block = input.shape()[self.axis] * inner;
            let xs = input.try_as_plain_ram()?;
            let xs = xs.as_slice::<u8>()?;
            if block > 0 {
                for (o, xs) in xs.chunks_exact(block).enumerate() {
                    let at = o * row + start;
                    self.look_up(table, xs, &mut ys[at..at + block]);
                }
            }
            start += block;
        }
        if self.int8 {
            // SAFETY: int8 has uint8's size, and every byte is an int8
            // value.
            unsafe { output.set_datum_type(i8::datum_type()) };
        }
        Ok(output)
    }

    /// `ys[j] = table[xs[j]]`, vectors at a time where the [`Isa`] has
    /// them, the rest one by one.
    fn look_up(&self, table: &[u8; 256], xs: &[u8], ys: &mut [u8]) {
        #[cfg(target_arch = "x86_64")]
        let done = if self.isa.avx512_vbmi() {
            // SAFETY: `avx512_vbmi` holds only where the CPU has AVX-512
            // F, BW and VBMI.
            unsafe { look_up_vbmi(table, xs, ys) }
        } else {
            0
        };
        #[cfg(target_arch = "aarch64")]
        let done = look_up_neon(table, xs, ys);
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        let done = 0;
        for (y, &x) in ys[done..].iter_mut().zip(&xs[done..]) {
            *y = table[usize::from(x)];
        }
    }

    /// The [`TableConcat`] in place of the quantization at `node` of
    /// `model` ([`QuantizeU8`]) of a concatenation (its one consumer, not
    /// an output) of dequantizations ([`DequantizeU8`]) of uint8
    /// tensors, with the inputs it reads (the dequantizations' inputs).
    pub(crate) fn replacing(
        model: &TypedModel,
        node: &TypedNode,
        isa: Isa,
    ) -> Option<(TableConcat, TVec<OutletId>)> {
        let quantization = node
            .op_as::<ElementWiseOp>()?
            .0
            .downcast_ref::<QuantizeU8>()?;
        let [concatenated] = node.inputs.as_slice() else {
            return None;
        };
        let concat = model.node(concatenated.node);
        let axis = concat.op_as::<TypedConcat>()?.axis;
        let alone = concat.outputs.len() == 1
            && concat.outputs[0].successors.len() == 1
            && !model.outputs.contains(concatenated);
        if !alone {
            return None;
        }
        let mut dequantizations = vec![];
        let mut inputs = tvec![];
        for outlet in &concat.inputs {
            let producer = model.node(outlet.node);
            let dequantization = producer
                .op_as::<ElementWiseOp>()?
                .0
                .downcast_ref::<DequantizeU8>()?;
            let &[input] = producer.inputs.as_slice() else {
                return None;
            };
            if model.outlet_fact(input).ok()?.datum_type != u8::datum_type() {
                return None;
            }
            dequantizations.push(dequantization);
            inputs.push(input);
        }
        let op = TableConcat::new(axis, &dequantizations, quantization, isa)?;
        Some((op, inputs))
    }
}

/// [`TableConcat::look_up`] 64 values at a time in AVX-512 VBMI: the
/// table's lower and upper halves each a two-register permutation of
/// the index's low seven bits, the upper where its top bit is set.
/// Returns how many values it looked up.
///
/// # Safety
/// The CPU has AVX-512 F, BW and VBMI.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vbmi")]
unsafe fn look_up_vbmi(table: &[u8; 256], xs: &[u8], ys: &mut [u8]) -> usize {
    use std::arch::x86_64::*;
    let quarters = table.as_chunks::<64>().0;
    // SAFETY: each quarter is the 64 bytes loaded.
    let [a, b, c, d] =
        std::array::from_fn(|q| unsafe { _mm512_loadu_si512(quarters[q].as_ptr().cast()) });
    let (xs, _) = xs.as_chunks::<64>();
    let (ys, _) = ys.as_chunks_mut::<64>();
    for (x, y) in xs.iter().zip(ys.iter_mut()) {
        // SAFETY: `x` and `y` are the 64 bytes loaded and stored.
        unsafe {
            let index = _mm512_loadu_si512(x.as_ptr().cast());
            let low = _mm512_permutex2var_epi8(a, index, b);
            let high = _mm512_permutex2var_epi8(c, index, d);
            let upper = _mm512_movepi8_mask(index);
            let value = _mm512_mask_blend_epi8(upper, low, high);
            _mm512_storeu_si512(y.as_mut_ptr().cast(), value);
        }
    }
    xs.len().min(ys.len()) * 64
}

/// [`TableConcat::look_up`] 16 values at a time in NEON: four lookups in
/// the table's quarters of the index less 0, 64, 128 and 192 (an index
/// past a quarter gives 0), or-ed. Returns how many values it looked up.
#[cfg(target_arch = "aarch64")]
fn look_up_neon(table: &[u8; 256], xs: &[u8], ys: &mut [u8]) -> usize {
    use std::arch::aarch64::*;
    let (xs, _) = xs.as_chunks::<16>();
    let (ys, _) = ys.as_chunks_mut::<16>();
    // SAFETY: NEON is part of every aarch64 target; each quarter of the
    // table is the 64 bytes of one `vld1q_u8_x4`, `x` and `y` the 16
    // bytes loaded and stored.
    unsafe {
        let quarters: [uint8x16x4_t; 4] =
            std::array::from_fn(|q| vld1q_u8_x4(table[64 * q..].as_ptr()));
        let sixty_four = vdupq_n_u8(64);
        for (x, y) in xs.iter().zip(ys.iter_mut()) {
            let mut index = vld1q_u8(x.as_ptr());
            let mut value = vqtbl4q_u8(quarters[0], index);
            for quarter in &quarters[1..] {
                index = vsubq_u8(index, sixty_four);
                value = vorrq_u8(value, vqtbl4q_u8(*quarter, index));
            }
            vst1q_u8(y.as_mut_ptr(), value);
        }
    }
    xs.len().min(ys.len()) * 16
}

impl Op for TableConcat {
    fn name(&self) -> StaticName {
        "TableConcat".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "axis: {}, {} inputs, into {} at {}",
            self.axis,
            self.tables.len(),
            if self.int8 { "int8" } else { "uint8" },
            self.isa
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for TableConcat {
    tract_onnx::tract_core::op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let inputs: Vec<&Tensor> = inputs.iter().map(|input| &**input).collect();
        Ok(tvec!(self.run(&inputs)?.into_tvalue()))
    }
}

impl TypedOp for TableConcat {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let first = inputs.first().context("TableConcat: no input")?;
        ensure!(
            self.axis < first.rank() && inputs.len() == self.tables.len(),
            "TableConcat: {} inputs of rank {} for {} tables on axis {}",
            inputs.len(),
            first.rank(),
            self.tables.len(),
            self.axis
        );
        let mut shape = first.shape.clone();
        let length: TDim = inputs
            .iter()
            .map(|fact| fact.shape[self.axis].clone())
            .sum();
        shape.set(self.axis, length);
        let datum_type = if self.int8 {
            i8::datum_type()
        } else {
            u8::datum_type()
        };
        Ok(tvec!(datum_type.fact(shape)))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{substitute, Activation};
    use tract_onnx::tract_core::ops::quant::{quantize_linear_u8, DequantizeLinearF32};

    /// tract's dequantizations of three uint8 tensors, their
    /// concatenation on axis 1 and its quantization, optimised, against
    /// the substitute's plan: the same bytes, at every level of this CPU
    /// (those without vector lookups keep tract's passes), with lengths
    /// that leave a tail after whole vectors, and every byte value in
    /// each input.
    #[test]
    fn matches_tract_passes() -> TractResult<()> {
        let scales = [(0.05f32, 3), (0.013, 0), (0.2, 128)];
        let channels = [3usize, 5, 2];
        let points = 71;
        let mut model = TypedModel::default();
        let mut inputs = tvec![];
        let mut dequantized = tvec![];
        for (i, (&(scale, zero_point), &c)) in scales.iter().zip(&channels).enumerate() {
            let x = model.add_source(format!("x{i}"), u8::fact([2, c, points]))?;
            let op = DequantizeLinearF32 { scale, zero_point };
            dequantized.push(model.wire_node(format!("dq{i}"), op, &[x])?[0]);
            let values: Vec<u8> = (0..2 * c * points).map(|v| (v * 37 + i) as u8).collect();
            inputs.push(Tensor::from_shape(&[2, c, points], &values)?.into_tvalue());
        }
        let concat = model.wire_node("concat", TypedConcat { axis: 1 }, &dequantized)?;
        let out = model.wire_node("q", quantize_linear_u8(1.0 / 0.03, 20), &concat)?;
        model.select_output_outlets(&out)?;
        let model = model.into_optimized()?;
        let want = model.clone().into_runnable()?.run(inputs.clone())?;
        let want = want[0].try_as_plain_ram()?;
        for isa in Isa::supported() {
            let mut model = model.clone();
            substitute(&mut model, isa);
            let tables = model
                .nodes()
                .iter()
                .filter(|n| n.op_is::<TableConcat>())
                .count();
            let lookups = isa.avx512_vbmi() || isa.neon();
            assert_eq!(tables, usize::from(lookups), "at {isa}");
            let got = model.into_runnable()?.run(inputs.clone())?;
            assert_eq!(got[0].datum_type(), want.datum_type(), "at {isa}");
            assert_eq!(got[0].shape(), want.shape(), "at {isa}");
            let got = got[0].try_as_plain_ram()?;
            assert_eq!(got.as_bytes(), want.as_bytes(), "at {isa}");
        }
        Ok(())
    }

    /// By hand: identity dequantizations (scale 1, zero point 0) and a
    /// quantization by 1/2 around 10, int8: each output is
    /// `(round_even(x / 2) + 10) ^ 0x80`; a wrong count of inputs is an
    /// error naming both.
    #[test]
    fn looks_up_a_hand_case() -> TractResult<()> {
        let dequantize = DequantizeU8 {
            scale: 1.0,
            zero_point: 0,
            activation: Activation::None,
            isa: Isa::best(),
        };
        let quantize = QuantizeU8 {
            multiplier: 0.5,
            zero_point: 10,
            int8: true,
            isa: Isa::best(),
        };
        let isa = Isa::supported()
            .into_iter()
            .find(|isa| isa.avx512_vbmi() || isa.neon());
        let Some(isa) = isa else {
            return Ok(());
        };
        let op =
            TableConcat::new(0, &[&dequantize, &dequantize], &quantize, isa).context("tables")?;
        let a: Vec<u8> = (0..70).map(|v| v * 3).collect();
        let b = [1u8, 3, 5, 255];
        let y = op.run(&[&tensor1(&a), &tensor1(&b)])?;
        assert_eq!(y.datum_type(), i8::datum_type());
        let want: Vec<i8> = a
            .iter()
            .chain(&b)
            .map(|&x| {
                (((f32::from(x) / 2.0).round_ties_even() as i32 + 10).min(255) as u8 ^ 0x80) as i8
            })
            .collect();
        assert_eq!(y.try_as_plain_ram()?.as_slice::<i8>()?, want);
        let wrong = op.run(&[&tensor1(&a)]);
        assert!(wrong.is_err_and(|e| e.to_string().contains("1 inputs for 2 tables")));
        Ok(())
    }
}
