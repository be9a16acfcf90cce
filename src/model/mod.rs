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
    let mut model = tract_onnx::onnx()
        .model_for_path(onnx)
        .with_context(|| format!("loading {}", onnx.display()))?;
    for (i, fact) in inputs.iter().enumerate() {
        model = model.with_input_fact(i, fact.clone())?;
    }
    model
        .into_optimized()
        .with_context(|| format!("optimising {}", onnx.display()))
}

/// The plan this crate runs: [`optimise`], then [`kernels::substitute`].
pub fn plan(onnx: &Path, inputs: &[InferenceFact]) -> TractResult<Arc<TypedSimplePlan>> {
    let mut model = optimise(onnx, inputs)?;
    kernels::substitute(&mut model);
    model.into_runnable()
}
