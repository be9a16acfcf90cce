//! tract's `GatherElements` of f32 or uint8 data by rows:
//! [`ElementGather`]; and
//! PointNet++'s interpolation, a `Gather` of rows, their products with
//! weights and the sum over the neighbours, as one pass:
//! [`WeightedGather`].
//!
//! The export gathers the RGB trunk's features at the chosen pixels
//! (`[1, C, S·S]` at `[1, C, N]` indices) and each point's category's
//! NOCS coordinates (`[1, K, 3, N]` on the category axis) element-wise.
//! tract looks up its fast case (the last axis, the same leading shape)
//! one value at a time through a vector it grows, and its other case
//! through ndarray's per-element coordinates. Here each row of the indices (its last axis) reads one row of
//! the data, its offset from the row's coordinates counted once, and
//! along the last axis the value 16 indices ahead is asked of the cache
//! (the chosen pixels' reads are misses). In the int8 graph the trunk's
//! features are uint8 before their dequantization: [`substitute`]
//! gathers them first and dequantizes the gathered values alone
//! ([`ElementGather::before_dequantization`]).
//!
//! [`substitute`]: crate::substitute

use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::{Gather, GatherElements};
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::math::Mul;
use tract_onnx::tract_core::ops::nn::{Reduce, Reducer};

use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;

use super::conv::copy_short;
use super::{in_halves, Replacement};
use crate::{DequantizeU8, Isa};

/// The data types an [`ElementGather`] gathers.
const GATHERED: [DatumType; 2] = [DatumType::F32, DatumType::U8];

/// For every coordinate of `indices` (i64, or an integer type cast to
/// it), the f32 or uint8 data at that coordinate with `axis` replaced by
/// the index there, negative ones counted from the end of `axis`:
/// tract's `GatherElements` of such data. The output has the indices'
/// shape and the data's type; off `axis` the indices may be shorter than
/// the data.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ElementGather {
    pub axis: usize,
}

impl ElementGather {
    /// The kernel for tract's `op` on f32 or uint8 `data`.
    pub(super) fn replacing(op: &GatherElements, data: &TypedFact) -> Option<ElementGather> {
        GATHERED
            .contains(&data.datum_type)
            .then_some(ElementGather { axis: op.axis })
    }

    /// Where `node` of `model` is an [`ElementGather`] of the output of a
    /// [`DequantizeU8`] read by it alone (and not an output of `model`):
    /// the patch that gathers the uint8 values and dequantizes the
    /// gathered ones (the same values: the dequantization and its
    /// activation are value by value), for `node`'s consumers.
    pub(crate) fn before_dequantization(
        model: &TypedModel,
        node: &TypedNode,
    ) -> TractResult<Option<TypedModelPatch>> {
        let (Some(gather), [data, indices]) = (node.op_as::<ElementGather>(), &*node.inputs) else {
            return Ok(None);
        };
        let producer = model.node(data.node);
        let dequantization = producer
            .op_as::<ElementWiseOp>()
            .filter(|op| op.0.downcast_ref::<DequantizeU8>().is_some());
        let (Some(dequantization), [bytes]) = (dequantization, &*producer.inputs) else {
            return Ok(None);
        };
        let output = OutletId::new(node.id, 0);
        let alone = producer.outputs.len() == 1
            && producer.outputs[0].successors.len() == 1
            && !model.outputs.contains(data);
        if !alone {
            return Ok(None);
        }
        let mut patch = TypedModelPatch::new(format!("{} before its dequantization", node.name));
        let inputs = patch.taps(model, &[*bytes, *indices])?;
        let gathered = patch.wire_node(&node.name, gather.clone(), &inputs)?;
        let name = format!("{}.dequantized", node.name);
        let dequantized = patch.wire_node(name, dequantization.clone(), &gathered)?[0];
        patch.shunt_outside(model, output, dequantized)?;
        Ok(Some(patch))
    }

    /// The gather of `data` at `indices`; an error naming the index and
    /// its position where one is outside `axis`, or where the shapes do
    /// not fit.
    pub fn run(&self, data: &Tensor, indices: &Tensor) -> TractResult<Tensor> {
        let (shape, index_shape) = (data.shape(), indices.shape());
        let axis = self.axis;
        let typed = GATHERED.contains(&data.datum_type());
        ensure!(
            typed
                && index_shape.len() == shape.len()
                && axis < shape.len()
                && index_shape.iter().zip(shape).enumerate().all(|(i, (&n, &d))| i == axis || n <= d),
            "ElementGather: {:?} data of {shape:?} at indices of {index_shape:?} on axis {axis}, wanted f32 \
             or uint8 of the same rank, the indices no longer off the axis",
            data.datum_type()
        );
        let indices = indices.cast_to::<i64>()?;
        let indices = indices.try_as_plain_ram()?;
        let indices = indices.as_slice::<i64>()?;
        let mut output = Tensor::zero_dt(data.datum_type(), index_shape)?;
        if data.datum_type() == u8::datum_type() {
            self.gather::<u8>(data, indices, index_shape, &mut output)?;
        } else {
            self.gather::<f32>(data, indices, index_shape, &mut output)?;
        }
        Ok(output)
    }

    /// [`run`](Self::run)'s gather of `data` (of type T) at `indices`
    /// (of `index_shape`) into `output`.
    fn gather<T: Datum + Copy>(
        &self,
        data: &Tensor,
        indices: &[i64],
        index_shape: &[usize],
        output: &mut Tensor,
    ) -> TractResult<()> {
        let (shape, axis) = (data.shape(), self.axis);
        let xs = data.try_as_plain_ram()?;
        let xs = xs.as_slice::<T>()?;
        let mut ys = output.try_as_plain_ram_mut()?;
        let ys = ys.as_slice_mut::<T>()?;
        let rank = shape.len();
        let last = rank - 1;
        let (row, length) = (index_shape[last], shape[axis]);
        if ys.is_empty() {
            return Ok(());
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
                let at = along(index, length).map(|k| if axis == last { k } else { j + k * step });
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
        Ok(())
    }
}

/// Where `index` lies along an axis of `length`, a negative one counted
/// from its end (ONNX's rule for every gather); none outside it.
fn along(index: i64, length: usize) -> Option<usize> {
    let at = if index < 0 {
        index + length as i64
    } else {
        index
    };
    usize::try_from(at).ok().filter(|&at| at < length)
}

/// How many values ahead a row's gather asks for the data it will read:
/// the trunk's features at the chosen pixels are 512 reads of lines
/// scattered over 36 KB per channel, each a miss.
const AHEAD: usize = 16;

/// Asks the cache for `xs[index]` where `index` is inside `xs`.
fn prefetch<T>(xs: &[T], index: i64) {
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
        let (Some(data), Some(indices)) = (inputs.first(), inputs.get(1)) else {
            bail!(
                "ElementGather: {} inputs, wanted data and indices",
                inputs.len()
            );
        };
        Ok(tvec!(data.datum_type.fact(indices.shape.clone())))
    }

    as_op!();
}

/// tract's `Gather` of f32 rows: for every index (negative ones counted
/// from the end of `axis`), the data's row there, the values after
/// `axis` (PointNet++'s grouping gathers each neighbour's features and
/// each centroid's, rows of 16 to 64 values). tract copies each row with
/// a call to `memcpy`; here each
/// row is copied inline, by vectors of 16, and an index outside the axis
/// is an error naming it (tract's panics).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RowGather {
    pub axis: usize,
}

impl RowGather {
    /// The kernel for tract's `op` on f32 `data` of rows of at least two
    /// values.
    pub(super) fn replacing(op: &Gather, data: &TypedFact) -> Option<RowGather> {
        let shape = data.shape.as_concrete()?;
        let row: usize = shape.get(op.axis + 1..)?.iter().product();
        (data.datum_type == f32::datum_type() && op.output_type.is_none() && row >= 2)
            .then_some(RowGather { axis: op.axis })
    }

    /// The rows of `data` at `indices` (of an integer type): the data's
    /// shape with `axis` replaced by the indices' shape; an error naming
    /// the index and its position where one is outside the axis.
    pub fn run(&self, data: &Tensor, indices: &Tensor) -> TractResult<Tensor> {
        let (shape, axis) = (data.shape(), self.axis);
        ensure!(
            data.datum_type() == f32::datum_type() && axis < shape.len(),
            "RowGather: {:?} data of {shape:?} on axis {axis}, wanted f32",
            data.datum_type()
        );
        let output_shape: TVec<usize> = shape[..axis]
            .iter()
            .chain(indices.shape())
            .chain(&shape[axis + 1..])
            .copied()
            .collect();
        let (length, row) = (shape[axis], shape[axis + 1..].iter().product::<usize>());
        // SAFETY: every value is written before it is read: every output row is
        // copied below.
        let mut output = unsafe { Tensor::uninitialized::<f32>(&output_shape)? };
        let indices = indices.cast_to::<i64>()?;
        let indices = indices.try_as_plain_ram()?;
        let indices = indices.as_slice::<i64>()?;
        let xs = data.try_as_plain_ram()?;
        let xs = xs.as_slice::<f32>()?;
        let mut ys = output.try_as_plain_ram_mut()?;
        let ys = ys.as_slice_mut::<f32>()?;
        if ys.is_empty() {
            return Ok(output);
        }
        // By output rows: row u is index u mod n of block u / n (the
        // leading axes'), n the indices.
        let (block, n) = (length * row, indices.len());
        in_halves(ys, row, |rows, ys| {
            let (mut b, mut i) = (rows.start / n, rows.start % n);
            for ys in ys.chunks_exact_mut(row) {
                let index = indices[i];
                let at = along(index, length).with_context(|| {
                    format!(
                        "RowGather: index {index} at [{i}] outside axis {axis} of length {length}"
                    )
                })?;
                copy_short(ys, &xs[b * block + at * row..][..row]);
                i += 1;
                if i == n {
                    (b, i) = (b + 1, 0);
                }
            }
            Ok(())
        })?;
        Ok(output)
    }
}

impl Op for RowGather {
    fn name(&self) -> StaticName {
        "RowGather".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("axis: {}", self.axis)])
    }

    op_as_typed_op!();
}

eval_by_run_of_two!(RowGather);

impl TypedOp for RowGather {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let (Some(data), Some(indices)) = (inputs.first(), inputs.get(1)) else {
            bail!("RowGather: data and indices wanted");
        };
        ensure!(
            self.axis < data.rank(),
            "RowGather: axis {} of {:?}",
            self.axis,
            data.shape
        );
        let shape: TVec<TDim> = data.shape[..self.axis]
            .iter()
            .chain(indices.shape.iter())
            .chain(&data.shape[self.axis + 1..])
            .cloned()
            .collect();
        Ok(tvec!(f32::fact(shape)))
    }

    as_op!();
}

/// For each of N points, the sum over its K neighbours of a weight times
/// the neighbour's row of the data: `out[.., n, 0, ..] = Σ_k w[.., n, k]
/// · data[.., index[n·K + k], ..]`, the rows along `axis`. PointNet++'s
/// feature propagation (the export's `three_interpolate`, K = 3): tract
/// runs it as a `Gather` that copies each row out (a `memcpy` call per
/// row), a product of the copies with the weights broadcast along the
/// rows, and a sum over the neighbours through ndarray, each a pass over
/// `N·K` rows. Here each output row is summed from the data's rows in
/// place (`cargo bench --bench kernels -- weighted_gather` compares the
/// two on the largest). The products and their sum are
/// tract's, in its order (each product rounded, then added from zero,
/// neighbour by neighbour), so the values are the same. A batch's
/// objects are one gather: the export offsets each object's indices to
/// its rows of the batch's.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct WeightedGather {
    /// The data's axis of rows, which the output has as `points` then
    /// an axis of 1.
    pub axis: usize,
    /// The points' shape, N of them: `[N]`, or a batch's `[B, N / B]`.
    pub points: TVec<usize>,
    /// Neighbours per point.
    pub neighbours: usize,
    /// The instructions of its sums.
    pub isa: Isa,
}

impl WeightedGather {
    /// Where `node` is tract's sum over the neighbours' axis of a product
    /// of gathered f32 rows, the gathered axis split into `[N, K]`, with
    /// weights of one value per row (`[.., N, K, 1, ..]`), and neither the
    /// rows nor their products read elsewhere: the kernel for the whole,
    /// reading the data, the indices and the weights.
    pub(super) fn replacing(
        model: &TypedModel,
        node: &TypedNode,
        isa: Isa,
    ) -> Option<Replacement<Self>> {
        let reduce = node.op_as::<Reduce>()?;
        let &[summed] = reduce.axes.as_slice() else {
            return None;
        };
        let single = |outlet: OutletId| {
            let node = model.node(outlet.node);
            (node.outputs.get(outlet.slot)?.successors.len() == 1).then_some(node)
        };
        let product = single(*node.inputs.first()?)?;
        let is_mul = product
            .op_as::<TypedBinOp>()
            .is_some_and(|op| op.0.is::<Mul>());
        if reduce.reducer != Reducer::Sum || !is_mul || summed == 0 {
            return None;
        }
        // The product's operands either way round: the split rows, the
        // weights.
        let operands = [*product.inputs.first()?, *product.inputs.get(1)?];
        operands.iter().enumerate().find_map(|(i, &rows)| {
            let weights = operands[1 - i];
            let split = single(rows)?;
            let AxisOp::Reshape(axis, from, to) = split.op_as::<AxisOp>()? else {
                return None;
            };
            let gather = single(*split.inputs.first()?)?;
            let op = gather.op_as::<Gather>()?;
            let (data, indices) = (*gather.inputs.first()?, *gather.inputs.get(1)?);
            let data_fact = model.outlet_fact(data).ok()?;
            let shape = data_fact.shape.as_concrete()?;
            let index_count = model.outlet_fact(indices).ok()?.shape.as_concrete()?;
            let (&[length], Some((neighbours, points))) = (index_count, to.split_last()) else {
                return None;
            };
            let neighbours = neighbours.to_usize().ok()?;
            let points = points
                .iter()
                .map(|d| d.to_usize().ok())
                .collect::<Option<TVec<usize>>>()?;
            let wanted: TVec<usize> = shape[..op.axis]
                .iter()
                .chain(&points)
                .copied()
                .chain([neighbours])
                .chain(shape[op.axis + 1..].iter().map(|_| 1))
                .collect();
            let weight_fact = model.outlet_fact(weights).ok()?;
            let fits = data_fact.datum_type == f32::datum_type()
                && op.output_type.is_none()
                && *axis == op.axis
                && !points.is_empty()
                && summed == op.axis + points.len()
                && from.as_slice() == [length.to_dim()]
                && weight_fact.shape.as_concrete()? == wanted.as_slice()
                && weight_fact.datum_type == f32::datum_type();
            fits.then(|| Replacement {
                op: WeightedGather {
                    axis: op.axis,
                    points,
                    neighbours,
                    isa,
                },
                inputs: tvec![data, indices, weights],
                replaced: OutletId::new(node.id, 0),
            })
        })
    }

    /// The weighted sums of `data`'s rows at `indices` (N·K of them, of
    /// an integer type; negative ones counted from the end of the axis)
    /// with `weights` (`[.., N, K, 1, ..]`); an error naming the index
    /// and its position where one is outside the axis, or where the
    /// shapes do not fit.
    pub fn run(&self, data: &Tensor, indices: &Tensor, weights: &Tensor) -> TractResult<Tensor> {
        let (axis, k) = (self.axis, self.neighbours);
        let shape = data.shape();
        let count = indices.len();
        let outer: usize = shape.get(..axis).map_or(0, |s| s.iter().product());
        let inner: usize = shape.get(axis + 1..).map_or(0, |s| s.iter().product());
        ensure!(
            data.datum_type() == f32::datum_type()
                && weights.datum_type() == f32::datum_type()
                && axis < shape.len()
                && indices.rank() == 1
                && k > 0
                && count == self.points.iter().product::<usize>() * k
                && weights.len() == outer * count,
            "WeightedGather: {:?} data of {shape:?} at indices of {:?} with {:?} weights of {:?} on axis \
             {axis}, wanted f32 data, {k} neighbours for each of {:?} points and one f32 weight per index",
            data.datum_type(),
            indices.shape(),
            weights.datum_type(),
            weights.shape(),
            self.points
        );
        let output_shape = self.output_shape(shape, |n| n);
        // SAFETY: every value is written before it is read: every output row
        // is written from its first neighbour's on.
        let mut output = unsafe { Tensor::uninitialized::<f32>(&output_shape)? };
        let indices = indices.cast_to::<i64>()?;
        let indices = indices.try_as_plain_ram()?;
        let indices = indices.as_slice::<i64>()?;
        let length = shape[axis];
        let xs = data.try_as_plain_ram()?;
        let xs = xs.as_slice::<f32>()?;
        let ws = weights.try_as_plain_ram()?;
        let ws = ws.as_slice::<f32>()?;
        let mut ys = output.try_as_plain_ram_mut()?;
        let ys = ys.as_slice_mut::<f32>()?;
        let rows = Rows {
            indices,
            length,
            inner,
            neighbours: k,
            axis,
        };
        #[cfg(target_arch = "x86_64")]
        if self.isa.avx512() {
            // SAFETY: an `Isa` at avx512 exists only where the CPU has
            // AVX-512F (`Isa::new`).
            unsafe { rows.sum_avx512(xs, ws, ys)? };
            return Ok(output);
        }
        rows.sum(xs, ws, ys)?;
        Ok(output)
    }

    /// The output's shape for data of `shape` (lengths or tract's
    /// dimensions, `dim` of a length): the axis of rows replaced by the
    /// points' shape and an axis of 1.
    fn output_shape<D: Clone>(&self, shape: &[D], dim: impl Fn(usize) -> D) -> TVec<D> {
        let (before, after) = shape.split_at(self.axis.min(shape.len()));
        let points = self.points.iter().map(|&n| dim(n));
        let rows = after.iter().skip(1).cloned();
        before
            .iter()
            .cloned()
            .chain(points)
            .chain([dim(1)])
            .chain(rows)
            .collect()
    }
}

/// A [`WeightedGather`]'s indices into the data's rows of `inner`
/// values, `length` of them along `axis`.
struct Rows<'a> {
    indices: &'a [i64],
    length: usize,
    inner: usize,
    neighbours: usize,
    axis: usize,
}

impl Rows<'_> {
    /// The row of the `i`th index; an error naming it where it is outside
    /// the axis.
    fn row(&self, i: usize) -> TractResult<usize> {
        let (index, length, k) = (self.indices[i], self.length, self.neighbours);
        along(index, length).with_context(|| {
            format!(
                "WeightedGather: index {index} at [{i}] (point {}, neighbour {}) outside axis {} \
                     of length {length}",
                i / k,
                i % k,
                self.axis
            )
        })
    }

    /// [`sum`](Self::sum) compiled for AVX-512F: the rows 16 values at a
    /// time.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn sum_avx512(&self, xs: &[f32], ws: &[f32], ys: &mut [f32]) -> TractResult<()> {
        self.sum(xs, ws, ys)
    }

    /// Each output row `ys` of `inner` values, for every block of the
    /// data `xs` before the axis: its neighbours' rows times their
    /// weights `ws`, summed from zero in the neighbours' order (inlined
    /// in [`sum_avx512`](Self::sum_avx512)).
    #[inline(always)]
    fn sum(&self, xs: &[f32], ws: &[f32], ys: &mut [f32]) -> TractResult<()> {
        let (inner, k, count) = (self.inner, self.neighbours, self.indices.len());
        if inner == 0 || self.length == 0 {
            // No rows to read: no output, or an index outside the axis.
            return if count > 0 && inner > 0 {
                self.row(0).map(|_| ())
            } else {
                Ok(())
            };
        }
        for ((xs, ws), ys) in xs
            .chunks_exact(self.length * inner)
            .zip(ws.chunks_exact(count))
            .zip(ys.chunks_exact_mut(count / k * inner))
        {
            for (point, (ys, ws)) in ys
                .chunks_exact_mut(inner)
                .zip(ws.chunks_exact(k))
                .enumerate()
            {
                for (j, &w) in ws.iter().enumerate() {
                    let xs = &xs[self.row(point * k + j)? * inner..][..inner];
                    // tract's sum starts from zero.
                    if j == 0 {
                        for (y, x) in ys.iter_mut().zip(xs) {
                            *y = 0.0 + w * x;
                        }
                    } else {
                        for (y, x) in ys.iter_mut().zip(xs) {
                            *y += w * x;
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

impl Op for WeightedGather {
    fn name(&self) -> StaticName {
        "WeightedGather".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "axis: {}, {:?} points of {} neighbours",
            self.axis, self.points, self.neighbours
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for WeightedGather {
    tract_onnx::tract_core::op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let [data, indices, weights] = inputs.as_slice() else {
            bail!(
                "WeightedGather: three inputs wanted, {} given",
                inputs.len()
            );
        };
        Ok(tvec!(self.run(data, indices, weights)?.into_tvalue()))
    }
}

impl TypedOp for WeightedGather {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let (Some(data), Some(indices)) = (inputs.first(), inputs.get(1)) else {
            bail!("WeightedGather: data and indices wanted");
        };
        let count = self.points.iter().product::<usize>() * self.neighbours;
        ensure!(
            self.axis < data.rank() && indices.rank() == 1 && indices.shape[0] == count.to_dim(),
            "WeightedGather: axis {} of {:?} at indices of {:?} for {:?} points of {} neighbours",
            self.axis,
            data.shape,
            indices.shape,
            self.points,
            self.neighbours
        );
        let shape = self.output_shape(&data.shape.to_tvec(), |n| n.to_dim());
        Ok(tvec!(f32::fact(shape)))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{against_tract, values};

    /// The tensors as a plan's inputs.
    fn inputs(tensors: [&Tensor; 3]) -> TVec<TValue> {
        tensors.iter().map(|t| (*t).clone().into_tvalue()).collect()
    }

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
            let bytes: Vec<u8> = (0..n).map(|i| (i * 89 % 256) as u8).collect();
            let bytes = Tensor::from_shape(shape, &bytes)?;
            let ours = ElementGather { axis }.run(&bytes, &indices)?;
            assert_eq!(ours, tract(axis, &bytes, &indices)?, "{case}, uint8");
        }
        Ok(())
    }

    /// tract's dequantization of uint8 data and the gather of its output
    /// (the trunk's features at the chosen pixels), optimised, against
    /// the substitute's plan at every level of this CPU: the same values,
    /// with the gather reading the uint8 data (and the one dequantization
    /// left, of the gathered values); a dequantization read by another
    /// node too stays before the gather.
    #[test]
    fn gathers_before_the_dequantization() -> TractResult<()> {
        use tract_onnx::tract_core::ops::quant::DequantizeLinearF32;
        for shared in [false, true] {
            let mut model = TypedModel::default();
            let x = model.add_source("x", u8::fact([1, 4, 90]))?;
            let at = model.add_source("at", i64::fact([1, 4, 17]))?;
            let op = DequantizeLinearF32 {
                scale: 0.07,
                zero_point: 9,
            };
            let dequantized = model.wire_node("dq", op, &[x])?[0];
            let gathered = model.wire_node("gather", GatherElements::new(2), &[dequantized, at])?;
            let outputs = if shared {
                vec![gathered[0], dequantized]
            } else {
                vec![gathered[0]]
            };
            model.select_output_outlets(&outputs)?;
            let model = model.into_optimized()?;
            let bytes: Vec<u8> = (0..360).map(|i| (i * 89 % 256) as u8).collect();
            let inputs = tvec![
                Tensor::from_shape(&[1, 4, 90], &bytes)?.into_tvalue(),
                indices(&[1, 4, 17], 90)?.into_tvalue(),
            ];
            let want = model.clone().into_runnable()?.run(inputs.clone())?;
            for isa in Isa::supported() {
                let case = format!("at {isa}, the dequantization shared: {shared}");
                let mut model = model.clone();
                crate::substitute(&mut model, isa);
                let plan = model.eval_order()?;
                let gathers: Vec<_> = plan
                    .iter()
                    .filter_map(|&id| {
                        let node = model.node(id);
                        node.op_is::<ElementGather>()
                            .then(|| node.outputs[0].fact.datum_type)
                    })
                    .collect();
                let read = if shared {
                    f32::datum_type()
                } else {
                    u8::datum_type()
                };
                assert_eq!(gathers, [read], "{case}");
                let got = model.into_runnable()?.run(inputs.clone())?;
                assert_eq!(got.len(), want.len(), "{case}");
                for (got, want) in got.iter().zip(&want) {
                    assert_eq!(**got, **want, "{case}");
                }
            }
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

    /// tract's values, bit for bit, through the substitution: the
    /// grouping's rows (`[M, C]` on the first axis), the feature
    /// propagation's (`[1, M, C]` on the second), indices of rank 2,
    /// rows of several axes, an inner axis; negative indices throughout;
    /// rows of one value left to tract.
    #[test]
    fn matches_tract_gather() -> TractResult<()> {
        let cases: &[(&[usize], usize, &[usize], bool)] = &[
            (&[50, 16], 0, &[120], true),
            (&[1, 40, 24], 1, &[33], true),
            (&[9, 6, 2, 5], 0, &[3, 4], true),
            (&[3, 8, 5], 1, &[11], true),
            (&[6, 7], 1, &[4], false),
        ];
        for &(shape, axis, at, taken) in cases {
            let case = format!("{shape:?} at {at:?} on axis {axis}");
            let n: usize = shape.iter().product();
            let data = Tensor::from_shape(shape, &values(n, 6))?;
            let positions: usize = at.iter().product();
            let length = shape[axis] as i64;
            let at = Tensor::from_shape(
                at,
                &(0..positions as i64)
                    .map(|i| (i * 37 + 5) % (2 * length) - length)
                    .collect::<Vec<_>>(),
            )?;
            let mut model = TypedModel::default();
            let x = model.add_source("data", f32::fact(shape))?;
            let i = model.add_source("indices", i64::fact(at.shape()))?;
            let out = model.wire_node("gather", Gather::new(axis), &[x, i])?;
            model.select_output_outlets(&out)?;
            let mut model = model.into_optimized()?;
            let inputs = tvec![data.into_tvalue(), at.into_tvalue()];
            let want = model.clone().into_runnable()?.run(inputs.clone())?;
            assert_eq!(
                crate::substitute(&mut model, Isa::best()),
                usize::from(taken),
                "{case}"
            );
            let got = model.into_runnable()?.run(inputs)?;
            assert_eq!(got[0], want[0], "{case}");
        }
        Ok(())
    }

    /// Hand-derived: rows (0, 1), (2, 3), (4, 5) at (2, -3, 1): (4, 5),
    /// (0, 1), (2, 3); an index of 3 or -4 names itself and its position.
    #[test]
    fn gathers_rows_by_hand_and_refuses_what_is_outside() -> TractResult<()> {
        let data = Tensor::from_shape(&[3, 2], &[0.0f32, 1.0, 2.0, 3.0, 4.0, 5.0])?;
        let at = Tensor::from_shape(&[3], &[2i64, -3, 1])?;
        let ours = RowGather { axis: 0 }.run(&data, &at)?;
        assert_eq!(ours.shape(), &[3, 2]);
        assert_eq!(
            ours.try_as_plain_ram()?.as_slice::<f32>()?,
            &[4.0, 5.0, 0.0, 1.0, 2.0, 3.0]
        );
        for bad in [3i64, -4] {
            let at = Tensor::from_shape(&[2], &[0i64, bad])?;
            let error = RowGather { axis: 0 }
                .run(&data, &at)
                .unwrap_err()
                .to_string();
            assert!(error.contains(&format!("index {bad} at [1]")), "{error}");
        }
        Ok(())
    }

    /// tract's `Gather` of rows on `axis` of `data`, split into
    /// `[N, K]` (or a batch's `[B, N, K]`: the weights' axes from `axis`
    /// on, as many more as the weights have than the data), times
    /// `weights` (first or second operand), summed over axis `summed`,
    /// as a decluttered model of three sources.
    fn interpolation(
        data: &Tensor,
        axis: usize,
        indices: &Tensor,
        weights: &Tensor,
        weights_first: bool,
        summed: usize,
    ) -> TractResult<TypedModel> {
        let mut model = TypedModel::default();
        let x = model.add_source("data", f32::fact(data.shape()))?;
        let at = model.add_source("indices", i64::fact(indices.shape()))?;
        let w = model.add_source("weights", f32::fact(weights.shape()))?;
        let rows = model.wire_node("gather", Gather::new(axis), &[x, at])?;
        let more = weights.rank() - data.rank();
        let split: TVec<usize> = weights.shape()[axis..=axis + more].into();
        let split = AxisOp::Reshape(
            axis,
            tvec![split.iter().product::<usize>().to_dim()],
            split.iter().map(|d| d.to_dim()).collect(),
        );
        let rows = model.wire_node("split", split, &rows)?;
        let operands = if weights_first {
            [w, rows[0]]
        } else {
            [rows[0], w]
        };
        let product = model.wire_node(
            "product",
            tract_onnx::tract_core::ops::math::mul(),
            &operands,
        )?;
        let sum = model.wire_node("sum", Reduce::new(tvec![summed], Reducer::Sum), &product)?;
        model.select_output_outlets(&sum)?;
        model.into_decluttered()
    }

    /// tract's values, bit for bit, through the substitute: the edge
    /// graph's pattern (`[1, M, C]` rows on axis 1, three neighbours),
    /// the weights the first operand, two batches, rank 2 on the first
    /// axis, rows of several inner axes, four neighbours and negative
    /// indices, the points of a batch (`[B, N]`, the export's rows of
    /// every object one axis); untouched where the weights vary along a
    /// row or the sum is over another axis.
    #[test]
    fn matches_tract_interpolation() -> TractResult<()> {
        // Data shape, axis, the points' shape, neighbours, weights first.
        type Case<'a> = (&'a [usize], usize, &'a [usize], usize, bool);
        let cases: &[Case] = &[
            (&[1, 10, 20], 1, &[7], 3, false),
            (&[1, 10, 20], 1, &[7], 3, true),
            (&[2, 9, 33], 1, &[5], 3, false),
            (&[12, 17], 0, &[6], 4, false),
            (&[1, 8, 5, 3], 1, &[4], 3, true),
            (&[12, 17], 0, &[2, 5], 3, false),
            (&[1, 10, 20], 1, &[3, 2], 3, true),
        ];
        for &(shape, axis, points, k, weights_first) in cases {
            let case = format!(
                "{shape:?} on axis {axis}, {points:?} x {k}, weights first {weights_first}"
            );
            let size: usize = shape.iter().product();
            let data = Tensor::from_shape(shape, &values(size, 1))?;
            let n: usize = points.iter().product();
            let at = indices(&[n * k], shape[axis])?;
            let weight_shape: TVec<usize> = shape[..axis]
                .iter()
                .chain(points)
                .copied()
                .chain([k])
                .chain(shape[axis + 1..].iter().map(|_| 1))
                .collect();
            let count = weight_shape.iter().product();
            let weights = Tensor::from_shape(&weight_shape, &values(count, 2))?;
            let summed = axis + points.len();
            let model = interpolation(&data, axis, &at, &weights, weights_first, summed)?;
            let found = against_tract(model, inputs([&data, &at, &weights]))?;
            assert_eq!(found.changed, 1, "{case}");
            assert_eq!(found.ours, found.tract, "{case}");
        }
        let data = Tensor::from_shape(&[1, 6, 4], &values(24, 3))?;
        let at = indices(&[6], 6)?;
        let along = Tensor::from_shape(&[1, 3, 2, 4], &values(24, 4))?;
        let model = interpolation(&data, 1, &at, &along, false, 2)?;
        let found = against_tract(model, inputs([&data, &at, &along]))?;
        assert_eq!(
            (found.changed, &found.ours),
            (0, &found.tract),
            "weights along the rows"
        );
        let weights = Tensor::from_shape(&[1, 3, 2, 1], &values(6, 5))?;
        let other_axis = Reduce::new(tvec![1], Reducer::Sum);
        let mut model = interpolation(&data, 1, &at, &weights, false, 2)?;
        let sum = model.output_outlets()?[0].node;
        model.node_mut(sum).op = Box::new(other_axis);
        let found = against_tract(model, inputs([&data, &at, &weights]))?;
        assert_eq!(found.changed, 0, "the sum over the points");
        Ok(())
    }

    /// Hand-derived: rows (1, 2), (3, 4), (5, 6) at (2, 0) and (-2, 1)
    /// with weights (0.5, 2), (1, -1): (4.5, 7) and (0, 0); an index of 3
    /// or -4 names itself, its position, point and neighbour; indices not
    /// a multiple of the neighbours, or weights short of one per index,
    /// are refused.
    #[test]
    fn interpolates_by_hand_and_refuses_what_is_outside() -> TractResult<()> {
        let op = WeightedGather {
            axis: 0,
            points: tvec![2],
            neighbours: 2,
            isa: Isa::best(),
        };
        let data = Tensor::from_shape(&[3, 2], &[1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0])?;
        let weights = Tensor::from_shape(&[2, 2, 1], &[0.5f32, 2.0, 1.0, -1.0])?;
        let at = Tensor::from_shape(&[4], &[2i64, 0, -2, 1])?;
        let ours = op.run(&data, &at, &weights)?;
        assert_eq!(ours.shape(), &[2, 1, 2]);
        assert_eq!(
            ours.try_as_plain_ram()?.as_slice::<f32>()?,
            &[4.5, 7.0, 0.0, 0.0]
        );
        for bad in [3i64, -4] {
            let at = Tensor::from_shape(&[4], &[0i64, 1, 2, bad])?;
            let error = op.run(&data, &at, &weights).unwrap_err().to_string();
            assert!(
                error.contains(&format!("index {bad} at [3] (point 1, neighbour 1)")),
                "{error}"
            );
        }
        let odd = Tensor::from_shape(&[3], &[0i64, 1, 2])?;
        assert!(op.run(&data, &odd, &weights).is_err());
        let short = Tensor::from_shape(&[3, 1], &[1.0f32, 1.0, 1.0])?;
        assert!(op.run(&data, &at, &short).is_err());
        Ok(())
    }
}
