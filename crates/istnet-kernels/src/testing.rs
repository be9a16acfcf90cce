//! What the kernels' tests share: deterministic inputs and the comparison
//! with tract's values.

use crate::Isa;
use tract_onnx::prelude::*;

/// Deterministic values in [-1, 1).
pub(super) fn values(n: usize, seed: usize) -> Vec<f32> {
    (0..n)
        .map(|i| ((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5 - 1.0)
        .collect()
}

/// Within `tolerance` of tract's values (the same infinities), NaN where
/// tract has NaN.
pub(super) fn assert_close(
    ours: &Tensor,
    tract: &Tensor,
    tolerance: f32,
    case: &str,
) -> TractResult<()> {
    assert_eq!(ours.shape(), tract.shape(), "{case}");
    let (ours, tract) = (ours.try_as_plain_ram()?, tract.try_as_plain_ram()?);
    let (ours, tract) = (ours.as_slice::<f32>()?, tract.as_slice::<f32>()?);
    for (i, (a, b)) in ours.iter().zip(tract).enumerate() {
        let same = a == b || (a - b).abs() <= tolerance || (a.is_nan() && b.is_nan());
        assert!(same, "{case}: value {i}: {a} against tract's {b}");
    }
    Ok(())
}

/// What [`against_tract`] found.
pub(super) struct Against {
    /// Nodes the crate's decluttered substitutes changed.
    pub changed: usize,
    /// The model with them, decluttered.
    pub model: TypedModel,
    /// tract's first output, and the substituted model's.
    pub tract: Tensor,
    pub ours: Tensor,
}

/// `model` decluttered and run on `inputs` as tract optimises it, and
/// with [`substitute_decluttered`](super::substitute_decluttered) first.
pub(super) fn against_tract(model: TypedModel, inputs: TVec<TValue>) -> TractResult<Against> {
    let model = model.into_decluttered()?;
    let run = |model: TypedModel| -> TractResult<Tensor> {
        let outputs = model
            .into_optimized()?
            .into_runnable()?
            .run(inputs.clone())?;
        Ok(outputs[0].clone().into_tensor())
    };
    let tract = run(model.clone())?;
    let mut ours = model;
    let changed = super::substitute_decluttered(&mut ours, Isa::best())?;
    Ok(Against {
        changed,
        tract,
        ours: run(ours.clone())?,
        model: ours,
    })
}
