//! The network in tract: an exported IST-Net graph (docs/MODEL.md) loaded,
//! typed with its input shapes and optimised by tract, then the crate's own
//! [`kernels`] put in place of the tract operators that are slow on robot
//! CPUs, and made into a runnable plan.

pub mod kernels;

use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use tract_onnx::prelude::*;

/// `onnx` loaded with one fact (type and shape) per input, in graph order,
/// and optimised by tract, as tract alone would run it.
pub fn optimise(onnx: &Path, inputs: &[InferenceFact]) -> TractResult<TypedModel> {
    let mut model = declutter(onnx, inputs)?;
    model
        .optimize()
        .with_context(|| format!("optimising {}", onnx.display()))?;
    Ok(model)
}

/// The model this crate runs: `onnx` typed and decluttered, then
/// [`kernels::substitute_decluttered`], tract's optimisation,
/// [`kernels::substitute`] and [`kernels::prefetch_weights`]; with how
/// many nodes the crate's kernels changed.
pub fn optimise_with_kernels(
    onnx: &Path,
    inputs: &[InferenceFact],
) -> TractResult<(TypedModel, usize)> {
    let mut model = declutter(onnx, inputs)?;
    let convolutions = kernels::substitute_decluttered(&mut model)
        .with_context(|| format!("replacing the convolutions of {}", onnx.display()))?;
    model
        .optimize()
        .with_context(|| format!("optimising {}", onnx.display()))?;
    let others = kernels::substitute(&mut model);
    kernels::prefetch_weights(&mut model)
        .with_context(|| format!("ordering the convolutions of {}", onnx.display()))?;
    Ok((model, convolutions + others))
}

/// The plan this crate runs: [`optimise_with_kernels`]' model.
pub fn plan(onnx: &Path, inputs: &[InferenceFact]) -> TractResult<Arc<TypedSimplePlan>> {
    optimise_with_kernels(onnx, inputs)?.0.into_runnable()
}

/// `onnx` loaded with one fact per input, typed and decluttered by tract.
fn declutter(onnx: &Path, inputs: &[InferenceFact]) -> TractResult<TypedModel> {
    let mut model = tract_onnx::onnx()
        .model_for_path(onnx)
        .with_context(|| format!("loading {}", onnx.display()))?;
    for (i, fact) in inputs.iter().enumerate() {
        model = model.with_input_fact(i, fact.clone())?;
    }
    model
        .into_typed()
        .and_then(|model| model.into_decluttered())
        .with_context(|| format!("typing {}", onnx.display()))
}
