//! Requantization of tract's int8 products by the cheapest rounding rule
//! where the rule cannot change a value.
//!
//! tract scales each product's 32-bit sums back to 8 bits inside its
//! matrix kernels: `round(v · mult / 2^(shift + 31))`, ties to even (ONNX's
//! rule). The tie-breaking costs instructions: on aarch64 the even rule
//! is 15 vector instructions per four values, rounding ties up 5 (the
//! rounding shift does it); on x86 ties away from zero is the shortest.
//! Every rule rounds to the nearest integer, so they differ only on ties,
//! and a tie needs `v · mult` to be an odd multiple of `2^(shift + 30)`:
//! with `mult = m · 2^z`, `m` odd, `v` must be an odd multiple of
//! `2^(shift + 30 − z)`. Where `|v|` is bounded below that (the product's
//! depth times the largest 8-bit product, plus the largest constant added
//! before the scaling), no tie can occur and [`tie_free`] changes the
//! rule: the same values, fewer instructions.

use tract_linalg::mmm::{MatMatMul, RoundingPolicy};
use tract_linalg::{BinOp, Scaler, WeightType};
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::matmul::optimized::{OptMatMul, ProtoFusedSpec};

use super::constant_input;

/// The tie rule with the shortest code in tract's int8 kernels of this
/// target.
#[cfg(target_arch = "aarch64")]
const CHEAPEST: RoundingPolicy = RoundingPolicy::PlusInf;
#[cfg(not(target_arch = "aarch64"))]
const CHEAPEST: RoundingPolicy = RoundingPolicy::Away;

/// `op` (the operator of `node` in `model`) with its requantization
/// rounding ties by [`CHEAPEST`], if it rounds ties to even and no value
/// it scales can be a tie; `None` where that is not proven.
pub(super) fn tie_free(model: &TypedModel, node: &TypedNode, op: &OptMatMul) -> Option<OptMatMul> {
    tie_free_by(model, node, op, CHEAPEST)
}

/// [`tie_free`] with ties rounded by `policy`.
pub(super) fn tie_free_by(
    model: &TypedModel,
    node: &TypedNode,
    op: &OptMatMul,
    policy: RoundingPolicy,
) -> Option<OptMatMul> {
    let mut scalers = op
        .micro_ops
        .iter()
        .enumerate()
        .filter_map(|(i, spec)| match spec {
            ProtoFusedSpec::Scaler(scaler) => Some((i, scaler)),
            _ => None,
        });
    let (at, scaler) = scalers.next()?;
    if scalers.next().is_some() || scaler.policy != RoundingPolicy::Even {
        return None;
    }
    let bound = bound_before(model, node, op, &op.micro_ops[..at])?;
    cannot_tie(scaler, bound).then(|| with_rounding(op, at, policy))
}

/// `op` with the scaler at `micro_ops[at]` rounding ties by `policy`.
fn with_rounding(op: &OptMatMul, at: usize, policy: RoundingPolicy) -> OptMatMul {
    let mut op = op.clone();
    if let ProtoFusedSpec::Scaler(scaler) = &mut op.micro_ops[at] {
        scaler.policy = policy;
    }
    op
}

/// Whether no `v` with `|v| <= bound` makes `v · mult / 2^(shift + 31)` a
/// tie (an odd multiple of 1/2).
fn cannot_tie(scaler: &Scaler, bound: i64) -> bool {
    let Some(mult) = scaler.mult.filter(|&m| m > 0) else {
        return false;
    };
    let shift = scaler.shift + 31;
    if !(1..63).contains(&shift) {
        return false;
    }
    let zeros = mult.trailing_zeros() as isize;
    if zeros >= shift {
        // Every product is a multiple of the divisor: nothing to round.
        return true;
    }
    bound < 1i64 << (shift - 1 - zeros)
}

/// A bound on `|v|` where `specs` (the fused operations before the
/// scaler) leave it: each product's depth times the largest product of
/// its operands' types, plus the largest magnitude of each constant
/// added or subtracted. `None` for any other operation, a constant that
/// is not one, or a bound past `i32` (where the sums would wrap).
fn bound_before(
    model: &TypedModel,
    node: &TypedNode,
    op: &OptMatMul,
    specs: &[ProtoFusedSpec],
) -> Option<i64> {
    let largest = |input: usize| -> Option<i64> {
        let (_, values) = constant_input::<i64>(model, node, input)?;
        values.iter().map(|v| v.checked_abs()).max()?
    };
    let additive = |op: &BinOp| matches!(op, BinOp::Add | BinOp::Sub | BinOp::SubF);
    let mut bound = 0i64;
    for spec in specs {
        let term = match spec {
            ProtoFusedSpec::AddMatMul { geo, packings, .. } => {
                let k = geo.k.to_i64().ok()?;
                let mut widest = 0;
                for (mode, (packing, _)) in packings.iter().enumerate() {
                    widest = widest.max(largest_product(op.mmm.get(mode)?.as_ref(), *packing)?);
                }
                k.checked_mul(widest)?
            }
            ProtoFusedSpec::BinPerRow(input, bin, _)
            | ProtoFusedSpec::BinPerCol(input, bin, _)
            | ProtoFusedSpec::BinScalar(input, bin)
                if additive(bin) =>
            {
                largest(*input)?
            }
            ProtoFusedSpec::AddRowColProducts(rows, cols) => {
                largest(*rows)?.checked_mul(largest(*cols)?)?
            }
            _ => return None,
        };
        bound = bound.checked_add(term)?;
    }
    (bound <= i64::from(i32::MAX)).then_some(bound)
}

/// The largest magnitude of one product of `mmm`'s operands in its
/// packing `packing`: 255² for any two 8-bit types (a bound for signed
/// and unsigned alike).
fn largest_product(mmm: &dyn MatMatMul, packing: usize) -> Option<i64> {
    let (a, b) = mmm.packings().get(packing)?;
    let eight_bits = |w: WeightType| {
        matches!(
            w,
            WeightType::Plain(
                DatumType::I8 | DatumType::U8 | DatumType::QI8(_) | DatumType::QU8(_)
            )
        )
    };
    (mmm.internal_type() == DatumType::I32
        && eight_bits(a.precursor())
        && eight_bits(b.precursor()))
    .then_some(255 * 255)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::substitute;
    use crate::Isa;
    use tract_onnx::tract_core::ops::einsum::EinSum;
    use tract_onnx::tract_core::ops::math::add;
    use tract_onnx::tract_core::ops::quant::scale;

    /// `scale · (A·B + bias)`, A a constant m x k int8 matrix, B the k x n
    /// int8 input, bias a constant per row, optimised by tract: an int8
    /// product with the addition and the scaling fused into its kernel.
    fn requantized_product(
        a: &Tensor,
        bias: &Tensor,
        factor: f32,
        n: usize,
    ) -> TractResult<TypedModel> {
        let k = a.shape()[1];
        let mut model = TypedModel::default();
        let b = model.add_source("b", i8::fact([k, n]))?;
        let a = model.add_const("a", a.clone())?;
        let product = model.wire_node(
            "product",
            EinSum::new("mk,kn->mn".parse()?, i32::datum_type()),
            &[a, b],
        )?;
        let bias = model.add_const("bias", bias.clone())?;
        let biased = model.wire_node("bias_add", add(), &[product[0], bias])?;
        let factor = model.add_const("factor", tensor2(&[[factor]]))?;
        let scaled = model.wire_node("scale", scale(), &[factor, biased[0]])?;
        model.select_output_outlets(&scaled)?;
        model.into_optimized()
    }

    /// The tie rules of the fused scalers in `model`'s products.
    fn policies(model: &TypedModel) -> Vec<RoundingPolicy> {
        let ops = model.nodes().iter().filter_map(|n| n.op_as::<OptMatMul>());
        ops.flat_map(|op| op.micro_ops.iter())
            .filter_map(|spec| match spec {
                ProtoFusedSpec::Scaler(s) => Some(s.policy),
                _ => None,
            })
            .collect()
    }

    fn int8(values: impl Iterator<Item = i32>, shape: &[usize]) -> TractResult<Tensor> {
        tensor1(&values.map(|v| v as i8).collect::<Vec<_>>()).into_shape(shape)
    }

    /// A scale of real graphs (k 288, 8-bit weights at both extremes,
    /// inputs sweeping the whole int8 range): the rule changes, and
    /// tract's kernels give exactly the values of the even rule.
    #[test]
    fn changes_the_rule_without_changing_a_value() -> TractResult<()> {
        let (m, k, n) = (32, 288, 70);
        let a = int8(
            (0..m * k).map(|i| {
                if i % 3 == 0 {
                    -128
                } else {
                    (i as i32 * 31) % 256 - 128
                }
            }),
            &[m, k],
        )?;
        let bias = tensor1(&(0..m as i32).map(|i| i * 977 - 15_000).collect::<Vec<_>>())
            .into_shape(&[m, 1])?;
        let mut model = requantized_product(&a, &bias, 0.002_223_333_6, n)?;
        assert_eq!(policies(&model), [RoundingPolicy::Even], "one fused scaler");
        for inputs in [
            int8((0..k * n).map(|i| (i as i32 * 7919) % 256 - 128), &[k, n])?,
            int8(
                (0..k * n).map(|i| if i % 2 == 0 { 127 } else { -128 }),
                &[k, n],
            )?,
        ] {
            let want = model
                .clone()
                .into_runnable()?
                .run(tvec!(inputs.clone().into()))?;
            // (Where tract's products read PackedI8K4 panels, the pack of
            // the input is substituted too.)
            let mut changed = model.clone();
            substitute(&mut changed, Isa::best());
            assert_eq!(policies(&changed), [CHEAPEST]);
            let got = changed.into_runnable()?.run(tvec!(inputs.into()))?;
            assert_eq!(got[0], want[0]);
        }
        model = requantized_product(&a, &bias, 0.000_456_303_47, n)?;
        substitute(&mut model, Isa::best());
        assert_eq!(policies(&model), [CHEAPEST], "a smaller scale, finer ties");
        Ok(())
    }

    /// 0.75 is 3·2⁻²: every even sum times 0.75 can be a tie (6 · 0.75 =
    /// 4.5), so the rule stays; and forcing it would change values, which
    /// the equality above would catch.
    #[test]
    fn keeps_the_rule_where_ties_occur() -> TractResult<()> {
        let (m, k, n) = (4, 3, 16);
        let a = int8((0..m * k).map(|_| 1), &[m, k])?;
        let bias = tensor1(&[0i32; 4]).into_shape(&[m, 1])?;
        let mut model = requantized_product(&a, &bias, 0.75, n)?;
        substitute(&mut model, Isa::best());
        assert_eq!(policies(&model), [RoundingPolicy::Even]);
        // Sums 3·b: 6 (a tie, 4.5) at b = 2, and odd multiples of 1.5 elsewhere.
        let inputs = int8((0..k * n).map(|i| (i % n) as i32 - 8), &[k, n])?;
        let want = model
            .clone()
            .into_runnable()?
            .run(tvec!(inputs.clone().into()))?;
        let (id, op) = model
            .nodes()
            .iter()
            .find_map(|n| n.op_as::<OptMatMul>().map(|op| (n.id, op)))
            .context("no OptMatMul")?;
        let at = op
            .micro_ops
            .iter()
            .position(|s| matches!(s, ProtoFusedSpec::Scaler(_)))
            .context("no scaler")?;
        let forced = with_rounding(op, at, CHEAPEST);
        model.node_mut(id).op = Box::new(forced);
        let got = model.into_runnable()?.run(tvec!(inputs.into()))?;
        assert_ne!(got[0], want[0]);
        Ok(())
    }

    /// Hand-derived: 0.75 = 0xC00000 · 2⁻²⁴ is mult 0x6000_0000 (29 zero
    /// bits), shift 0: ties at odd multiples of 2¹, so only |v| < 2 is
    /// safe. A scale with an odd mantissa near 2⁻¹⁰ leaves |v| < 2³¹ safe.
    #[test]
    fn tie_bounds_by_hand() {
        let scaler = Scaler::new(0.75, RoundingPolicy::Even);
        assert_eq!((scaler.mult, scaler.shift), (Some(0x6000_0000), 0));
        assert!(cannot_tie(&scaler, 1));
        assert!(!cannot_tie(&scaler, 2));
        let odd = f32::from_bits((117 << 23) | 1);
        let scaler = Scaler::new(odd, RoundingPolicy::Even);
        assert!(cannot_tie(&scaler, i64::from(i32::MAX)));
        let power = Scaler::new(0.25, RoundingPolicy::Even);
        assert!(
            !cannot_tie(&power, 0),
            "a shift without multiplier is left alone"
        );
    }
}
