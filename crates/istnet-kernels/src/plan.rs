//! The plan: an exported IST-Net graph (docs/MODEL.md) loaded, typed with
//! its input shapes and optimised by tract, then the crate's kernels put
//! in place of the tract operators that are slow on robot CPUs, and made
//! into a runnable plan.

use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use tract_onnx::prelude::*;

use crate::Isa;

/// `onnx` loaded with one fact (type and shape) per input, in graph order,
/// and optimised by tract, as tract alone would run it.
pub fn optimise(onnx: &Path, inputs: &[InferenceFact]) -> TractResult<TypedModel> {
    let mut model = declutter(onnx, inputs)?;
    model
        .optimize()
        .with_context(|| format!("optimising {}", onnx.display()))?;
    Ok(model)
}

/// The model this crate runs with the kernels of `isa`: `onnx` typed and
/// decluttered, then [`crate::substitute_decluttered`], tract's
/// optimisation, [`substitute`](crate::substitute) and
/// [`crate::prefetch_weights`]; with how many nodes the kernels changed.
pub fn optimise_with_kernels(
    onnx: &Path,
    inputs: &[InferenceFact],
    isa: Isa,
) -> TractResult<(TypedModel, usize)> {
    let mut model = declutter(onnx, inputs)?;
    let convolutions = crate::substitute_decluttered(&mut model, isa)
        .with_context(|| format!("replacing the convolutions of {}", onnx.display()))?;
    model
        .optimize()
        .with_context(|| format!("optimising {}", onnx.display()))?;
    let others = crate::substitute(&mut model, isa);
    crate::prefetch_weights(&mut model)
        .with_context(|| format!("ordering the convolutions of {}", onnx.display()))?;
    Ok((model, convolutions + others))
}

/// The plan this crate runs: [`optimise_with_kernels`]' model, with the
/// kernels of the level `ISTNET_ISA` names or else the best this CPU runs
/// ([`Isa::from_env`]).
pub fn plan(onnx: &Path, inputs: &[InferenceFact]) -> TractResult<Arc<TypedSimplePlan>> {
    plan_for(onnx, inputs, Isa::from_env()?)
}

/// The plan with the kernels of `isa`.
pub fn plan_for(
    onnx: &Path,
    inputs: &[InferenceFact],
    isa: Isa,
) -> TractResult<Arc<TypedSimplePlan>> {
    optimise_with_kernels(onnx, inputs, isa)?.0.into_runnable()
}

/// Keeps the memory a plan's run frees in the process's heap for its next
/// run, where the C library is glibc (elsewhere, nothing).
///
/// tract allocates every node's output afresh on each run. glibc hands
/// blocks of more than its threshold (128 KiB at first) out of their own
/// mappings and returns the heap's free top to the system beyond another,
/// so the next run's tensors fault their pages in again (thousands of
/// page faults per run of a batch of edge objects). With blocks of up to 32 MiB from the heap and a free top
/// of up to 1 GiB kept, a run after the first faults none in. Process
/// wide, so called by the programs that run plans, not by [`plan`].
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: `mallopt` only sets the allocator's parameters; glibc takes
    // them at any time, from any thread.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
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
