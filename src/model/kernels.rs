//! The crate's replacements for tract operators that tract 0.23 runs one
//! value at a time, substituted into an optimised model by [`substitute`].
//!
//! - [`QuantizeU8`] for tract's `QuantizeLinearU8` (every float-to-uint8
//!   border of an int8 graph): tract rounds each value through a branchy
//!   bit-level function the compiler cannot vectorise; here the rounding
//!   is an addition of 1.5·2²³, which rounds to nearest, ties to even,
//!   exactly as tract does, and leaves the integer in the low mantissa
//!   bits: multiply, clamp, add, integer subtract and saturate, all in
//!   vector registers.
//!
//! A substitute gives bit-identical outputs to the operator it replaces
//! (tests below), so a graph's checks against ONNX Runtime hold unchanged.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::element_wise::{ElementWiseMiniOp, ElementWiseOp};
use tract_onnx::tract_core::ops::quant::QuantizeLinearU8;

/// `round(x · multiplier) + zero_point`, saturated to `0..=255`, of f32
/// values: ONNX QuantizeLinear to uint8, `multiplier` being 1/scale.
#[derive(Debug, Clone, PartialEq)]
pub struct QuantizeU8 {
    pub multiplier: f32,
    pub zero_point: u8,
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
    /// Quantizes `xs` into `ys` (same length). NaN gives the zero point, as
    /// in tract.
    pub fn run(&self, xs: &[f32], ys: &mut [u8]) {
        let zero_point = i32::from(self.zero_point);
        for (x, y) in xs.iter().zip(ys.iter_mut()) {
            let scaled = x * self.multiplier;
            let scaled = if scaled.is_nan() {
                0.0
            } else {
                scaled.clamp(-LIMIT, LIMIT)
            };
            // The sum's low mantissa bits are the rounded value, offset.
            let rounded = (scaled + ROUND).to_bits() as i32 - ROUND.to_bits() as i32;
            *y = (rounded + zero_point).clamp(0, 255) as u8;
        }
    }
}

impl ElementWiseMiniOp for QuantizeU8 {
    fn name(&self) -> String {
        "QuantizeU8".into()
    }

    fn output_type(&self, input_type: DatumType) -> Option<DatumType> {
        (input_type == f32::datum_type()).then(u8::datum_type)
    }

    fn eval_out_of_place(&self, t: &Tensor, _out_dt: Option<DatumType>) -> TractResult<Tensor> {
        let mut out = Tensor::zero::<u8>(t.shape())?;
        let xs = t.try_as_plain_ram()?;
        let mut ys = out.try_as_plain_ram_mut()?;
        self.run(xs.as_slice::<f32>()?, ys.as_slice_mut::<u8>()?);
        Ok(out)
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "multiplier: {} zero_point: {}",
            self.multiplier, self.zero_point
        )])
    }
}

/// Puts the crate's kernels in place of the tract operators they replace,
/// where the operator's input is f32. Returns how many nodes changed.
pub fn substitute(model: &mut TypedModel) -> usize {
    let mut changed = 0;
    for id in 0..model.nodes().len() {
        let node = model.node(id);
        let Some(input) = node.inputs.first() else {
            continue;
        };
        let is_f32 = model
            .outlet_fact(*input)
            .is_ok_and(|f| f.datum_type == f32::datum_type());
        let replacement = node.op_as::<ElementWiseOp>().and_then(|op| {
            let q = op.0.downcast_ref::<QuantizeLinearU8>().filter(|_| is_f32)?;
            let kernel = QuantizeU8 {
                multiplier: q.scale,
                zero_point: q.zero_point,
            };
            Some(ElementWiseOp(Box::new(kernel), op.1))
        });
        if let Some(op) = replacement {
            model.node_mut(id).op = Box::new(op);
            changed += 1;
        }
    }
    changed
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::quant::quantize_linear_u8;

    /// Hand-derived: multiplier 1, zero point 128.
    #[test]
    fn rounds_ties_to_even_and_saturates() {
        let q = QuantizeU8 {
            multiplier: 1.0,
            zero_point: 128,
        };
        let xs = [
            0.5,
            1.5,
            2.5,
            -0.5,
            -1.5,
            -2.5,
            0.49999997,
            126.5,
            127.5,
            -128.5,
            -129.0,
            1e30,
            f32::NEG_INFINITY,
            f32::NAN,
        ];
        let want = [
            128, 130, 130, 128, 126, 126, 128, 254, 255, 0, 0, 255, 0, 128,
        ];
        let mut ys = [0u8; 14];
        q.run(&xs, &mut ys);
        assert_eq!(ys, want);
    }

    /// Every value of a dense grid, ties included, against tract's own
    /// operator, through the graph substitution.
    #[test]
    fn substitute_matches_tract_quantize_linear() -> TractResult<()> {
        let xs: Vec<f32> = (-40_000..40_000).map(|i| i as f32 * 0.0125).collect();
        let input = tensor1(&xs);
        for (scale, zero_point) in [(0.1f32, 0u8), (0.05, 128), (0.0173, 3), (2.0, 255)] {
            let mut model = TypedModel::default();
            let source = model.add_source("x", f32::fact([xs.len()]))?;
            let tract_op = quantize_linear_u8(scale.recip(), zero_point);
            let out = model.wire_node("q", tract_op, &[source])?;
            model.select_output_outlets(&out)?;
            let want = model
                .clone()
                .into_runnable()?
                .run(tvec!(input.clone().into()))?;
            assert_eq!(substitute(&mut model), 1);
            assert_eq!(model.node(1).op.name(), "QuantizeU8");
            let got = model.into_runnable()?.run(tvec!(input.clone().into()))?;
            assert_eq!(got[0].datum_type(), u8::datum_type());
            assert_eq!(
                got[0].try_as_plain_ram()?.as_slice::<u8>()?,
                want[0].try_as_plain_ram()?.as_slice::<u8>()?,
                "scale {scale} zero point {zero_point}"
            );
        }
        Ok(())
    }

    #[test]
    fn leaves_other_operators() -> TractResult<()> {
        let mut model = TypedModel::default();
        let source = model.add_source("x", f32::fact([4]))?;
        let out = model.wire_node("abs", tract_onnx::tract_core::ops::math::abs(), &[source])?;
        model.select_output_outlets(&out)?;
        assert_eq!(substitute(&mut model), 0);
        Ok(())
    }
}
