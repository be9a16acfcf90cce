//! tract's `GatherElements` of f32 data by rows: [`ElementGather`].
//!
//! The export gathers the RGB trunk's features at the chosen pixels
//! (`[1, C, S·S]` at `[1, C, N]` indices) and each point's category's
//! NOCS coordinates (`[1, K, 3, N]` on the category axis) element-wise.
//! tract looks up its fast case (the last axis, the same leading shape)
//! one value at a time through a vector it grows, and its other case
//! through ndarray's per-element coordinates: 75 and 47 µs of the edge
//! graph. Here each row of the indices (its last axis) reads one row of
//! the data, its offset from the row's coordinates counted once, and
//! along the last axis the value 16 indices ahead is asked of the cache
//! (the chosen pixels' reads are misses): 65-72 and 7 µs.

use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::GatherElements;

/// For every coordinate of `indices` (i64, or an integer type cast to
/// it), the f32 data at that coordinate with `axis` replaced by the
/// index there, negative ones counted from the end of `axis`: tract's
/// `GatherElements` of f32 data. The output has the indices' shape; off
/// `axis` the indices may be shorter than the data.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ElementGather {
    pub axis: usize,
}

impl ElementGather {
    /// The kernel for tract's `op` on f32 `data`.
    pub(super) fn replacing(op: &GatherElements, data: &TypedFact) -> Option<ElementGather> {
        (data.datum_type == f32::datum_type()).then_some(ElementGather { axis: op.axis })
    }

    /// The gather of `data` at `indices`; an error naming the index and
    /// its position where one is outside `axis`, or where the shapes do
    /// not fit.
    pub fn run(&self, data: &Tensor, indices: &Tensor) -> TractResult<Tensor> {
        let (shape, index_shape) = (data.shape(), indices.shape());
        let axis = self.axis;
        ensure!(
            data.datum_type() == f32::datum_type()
                && index_shape.len() == shape.len()
                && axis < shape.len()
                && index_shape.iter().zip(shape).enumerate().all(|(i, (&n, &d))| i == axis || n <= d),
            "ElementGather: {:?} data of {shape:?} at indices of {index_shape:?} on axis {axis}, wanted f32 of \
             the same rank, the indices no longer off the axis",
            data.datum_type()
        );
        let indices = indices.cast_to::<i64>()?;
        let indices = indices.try_as_plain_ram()?;
        let indices = indices.as_slice::<i64>()?;
        let xs = data.try_as_plain_ram()?;
        let xs = xs.as_slice::<f32>()?;
        let mut output = Tensor::zero::<f32>(index_shape)?;
        let mut ys = output.try_as_plain_ram_mut()?;
        let ys = ys.as_slice_mut::<f32>()?;
        let rank = shape.len();
        let last = rank - 1;
        let (row, length) = (index_shape[last], shape[axis] as i64);
        if ys.is_empty() {
            return Ok(output);
        }
        // The data's strides, and the coordinates of the output row
        // (every axis but the last) with its offset in the data.
        let mut strides: TVec<usize> = tvec![1; rank];
        for i in (0..last).rev() {
            strides[i] = strides[i + 1] * shape[i + 1];
        }
        let mut coordinates: TVec<usize> = tvec![0; last];
        let mut offset = 0;
        let step = strides[axis];
        for (ys, indices) in ys.chunks_exact_mut(row).zip(indices.chunks_exact(row)) {
            let xs = &xs[offset..];
            for (j, (y, &index)) in ys.iter_mut().zip(indices).enumerate() {
                if axis == last {
                    if let Some(&ahead) = indices.get(j + AHEAD) {
                        prefetch(xs, ahead);
                    }
                }
                let k = if index < 0 { index + length } else { index };
                let at = usize::try_from(k)
                    .ok()
                    .filter(|&k| k < shape[axis])
                    .map(|k| if axis == last { k } else { j + k * step });
                let Some(value) = at.and_then(|at| xs.get(at)) else {
                    bail!(
                        "ElementGather: index {index} at {:?} outside axis {axis} of length {length}",
                        [&coordinates[..], &[j]].concat()
                    );
                };
                *y = *value;
            }
            // The next row's coordinates: the last of them that can
            // still grow does, those after it start again.
            for i in (0..last).rev() {
                if i != axis {
                    offset += strides[i];
                }
                coordinates[i] += 1;
                if coordinates[i] < index_shape[i] {
                    break;
                }
                if i != axis {
                    offset -= strides[i] * index_shape[i];
                }
                coordinates[i] = 0;
            }
        }
        Ok(output)
    }
}

/// How many values ahead a row's gather asks for the data it will read:
/// the trunk's features at the chosen pixels are 512 reads of lines
/// scattered over 36 KB per channel, each a miss (93 → 71 µs).
const AHEAD: usize = 16;

/// Asks the cache for `xs[index]` where `index` is inside `xs`.
fn prefetch(xs: &[f32], index: i64) {
    #[cfg(target_arch = "x86_64")]
    if let Some(value) = usize::try_from(index).ok().and_then(|i| xs.get(i)) {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        // SAFETY: a prefetch reads nothing into the program; the address
        // is a value of `xs`.
        unsafe { _mm_prefetch::<_MM_HINT_T0>(std::ptr::from_ref(value).cast()) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (xs, index);
}

impl Op for ElementGather {
    fn name(&self) -> StaticName {
        "ElementGather".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("axis: {}", self.axis)])
    }

    op_as_typed_op!();
}

eval_by_run_of_two!(ElementGather);

impl TypedOp for ElementGather {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let indices = inputs.get(1).context("ElementGather: no indices")?;
        Ok(tvec!(f32::fact(indices.shape.clone())))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernels::testing::values;

    /// tract's own `GatherElements` on the same inputs.
    fn tract(axis: usize, data: &Tensor, indices: &Tensor) -> TractResult<Tensor> {
        let outputs = GatherElements::new(axis).eval(
            &EvalContext::out_of_plan(),
            tvec![data.clone().into_tvalue(), indices.clone().into_tvalue()],
        )?;
        Ok(outputs[0].clone().into_tensor())
    }

    /// Indices in [-length, length) for `shape`, deterministic.
    fn indices(shape: &[usize], length: usize) -> TractResult<Tensor> {
        let n: usize = shape.iter().product();
        let values: Vec<i64> = (0..n)
            .map(|i| ((i * 7919 + 13) % (2 * length)) as i64 - length as i64)
            .collect();
        Tensor::from_shape(shape, &values)
    }

    /// tract's values: the edge graph's two gathers (the last axis with
    /// the same leading shape; the category axis of NOCS coordinates
    /// with one index row per coordinate), an inner axis with shorter
    /// indices on every other axis, the first axis, rank 1, and i32
    /// indices; negative indices throughout.
    #[test]
    fn matches_tract_gather_elements() -> TractResult<()> {
        let cases: &[(&[usize], usize, &[usize])] = &[
            (&[1, 4, 90], 2, &[1, 4, 17]),
            (&[1, 5, 3, 20], 1, &[1, 1, 3, 20]),
            (&[3, 6, 7, 5], 2, &[2, 4, 9, 3]),
            (&[6, 4], 0, &[3, 2]),
            (&[11], 0, &[30]),
        ];
        for &(shape, axis, at) in cases {
            let case = format!("{shape:?} at {at:?} on axis {axis}");
            let n: usize = shape.iter().product();
            let data = Tensor::from_shape(shape, &values(n, 4))?;
            let indices = indices(at, shape[axis])?;
            let ours = ElementGather { axis }.run(&data, &indices)?;
            assert_eq!(ours, tract(axis, &data, &indices)?, "{case}");
            let narrow = indices.cast_to::<i32>()?.into_owned();
            assert_eq!(
                ElementGather { axis }.run(&data, &narrow)?,
                ours,
                "{case}, i32"
            );
        }
        Ok(())
    }

    /// Hand-derived: rows (0, 1, 2) and (3, 4, 5) gathered along the last
    /// axis at (2, -3) and (-1, 1): 2, 0 and 5, 4; an index of 3 or -4
    /// names itself and its position; indices longer than the data off
    /// the axis, or of another rank, are refused.
    #[test]
    fn gathers_by_hand_and_refuses_what_is_outside() -> TractResult<()> {
        let data = Tensor::from_shape(&[2, 3], &[0.0f32, 1.0, 2.0, 3.0, 4.0, 5.0])?;
        let at = Tensor::from_shape(&[2, 2], &[2i64, -3, -1, 1])?;
        let ours = ElementGather { axis: 1 }.run(&data, &at)?;
        assert_eq!(
            ours.try_as_plain_ram()?.as_slice::<f32>()?,
            &[2.0, 0.0, 5.0, 4.0]
        );
        for bad in [3i64, -4] {
            let at = Tensor::from_shape(&[2, 2], &[0i64, 1, 2, bad])?;
            let error = ElementGather { axis: 1 }
                .run(&data, &at)
                .unwrap_err()
                .to_string();
            assert!(error.contains(&format!("index {bad} at [1, 1]")), "{error}");
        }
        let longer = Tensor::from_shape(&[3, 1], &[0i64, 0, 0])?;
        assert!(ElementGather { axis: 1 }.run(&data, &longer).is_err());
        let flat = Tensor::from_shape(&[2], &[0i64, 0])?;
        assert!(ElementGather { axis: 1 }.run(&data, &flat).is_err());
        Ok(())
    }
}
