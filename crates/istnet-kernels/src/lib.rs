//! istnet-kernels: exported IST-Net graphs made into fast tract plans.
//!
//! It owns the way from an ONNX file to a runnable plan ([`plan`]: load,
//! type, declutter, substitute, optimise, substitute again) and the
//! kernels it puts in place of tract operators that are slow on robot
//! CPUs. It patches tract's internals (`OptMatMul` micro-ops, packed int8
//! formats), so it pins the exact tract release it was written against;
//! `tests/substitutions.rs` counts what it replaces in the exported graphs
//! and fails when a tract upgrade stops a pattern from matching. Which
//! instructions the kernels use is decided once per plan ([`Isa`]: the
//! CPU's best level, or the one `ISTNET_ISA` names; the [`isa`] module).
//!
//! The replacements for tract operators that tract 0.23 runs one
//! value at a time (or, for [`DirectConv`], as products that gather their
//! operand or store their tiles a value at a time), substituted into an
//! optimised model by [`substitute`] and into a decluttered one, before
//! tract's code generation, by [`substitute_decluttered`]; then
//! [`prefetch_weights`] links each [`DirectConv`] to the next one the plan
//! runs, whose weights it prefetches.
//!
//! - [`DirectConv`] for tract's f32 `Conv` with a 3x3 kernel, stride 1
//!   and the image's size kept (the RGB extractor's convolutions but the
//!   strided ones), and for the products (with their bias) that tract
//!   makes of 1x1 convolutions, on x86 with AVX2 and FMA: tract makes the
//!   3x3 ones products of the weights with patches it gathers panel by
//!   panel, and stores the 1x1 ones' tiles along their strided axis; here
//!   the input is copied once into zero-padded planes in which every tap
//!   is a fixed offset, and tiles of eight output channels by 48
//!   positions (AVX-512) sum in registers (the `conv` module). A 1x1
//!   convolution over a `Concat`, which tract's declutter splits into one
//!   product per concatenated input and a chain of additions (the
//!   estimators' and the pyramid pooling's: 5 products and 5 passes over
//!   the sums), is one `DirectConv` of the inputs in turn; an `Add` of
//!   another input after it (a ResNet shortcut) is taken in before its
//!   activation.
//! - [`SparseProduct`] for tract's f32 products with a constant matrix of
//!   at most four nonzero entries per output (the export's bilinear
//!   resizing, `A_h · x · A_w^T`), on x86 with AVX2 and FMA and on
//!   aarch64 (there where some output skips a term): tract runs them as
//!   dense products (48 terms per value where two are nonzero); here each
//!   output sums its nonzero entries only (the `interpolation` module).
//! - [`QuantizeU8`] for tract's `QuantizeLinearU8` (every float-to-uint8
//!   border of an int8 graph): tract rounds each value through a branchy
//!   bit-level function the compiler cannot vectorise; here the rounding
//!   is an addition of 1.5·2²³, which rounds to nearest, ties to even,
//!   exactly as tract does, and leaves the integer in the low mantissa
//!   bits: multiply, clamp, add, integer subtract and saturate, all in
//!   vector registers. On aarch64, NEON's rounding conversion and
//!   saturating narrowings do the same in fewer instructions; with
//!   AVX-512, sixteen values a register. [`DequantizeU8`] for tract's
//!   `DequantizeLinearF32` of uint8 (the borders back to float), which
//!   converts one value at a time on x86: widened, offset, converted and
//!   scaled eight (AVX2) or sixteen (AVX-512) at a time, with the ReLU or
//!   PReLU that follows it alone (decluttered) taken in.
//!   [`RequantizedSum`] for a dequantization, the `Add` of another value,
//!   the activation and the quantization after them (the estimators'
//!   per-point features plus their global one, the ResNet shortcuts read
//!   once): one pass from bytes to bytes in place of four over floats.
//!   Where tract offsets uint8 values into int8 for its int8 products
//!   (`OffsetU8asI8`), the [`QuantizeU8`], [`RequantizedSum`] or
//!   [`ProductK4`] before it writes the int8 values itself. A
//!   [`QuantizeU8`] of a `Concat` of [`DequantizeU8`]s (the estimators'
//!   concatenated per-point features) is one [`TableConcat`], with
//!   AVX-512 VBMI or NEON: each input's dequantization and the
//!   quantization after them are one table of 256 bytes, looked up a
//!   vector at a time (the `lookup` module).
//! - [`MaxOverLastAxis`] for tract's `OptMaxPool` where the window is the
//!   whole last axis (PointNet++'s max over the K neighbours, a (1, K)
//!   max pool in the export): tract walks the window one tap at a time
//!   through its generic patch loop; here float rows are read in eight
//!   lanes at once, integer rows of the export's lengths with vector
//!   maxima.
//! - [`WindowMax`] for tract's other f32 and u8 `OptMaxPool`s of NCHW
//!   images (the ResNet stem's 3x3, stride 2): tract walks each window one value
//!   at a time; here output rows are maxima of whole input rows, then of
//!   each window's columns (for the stem's, of pairs of the row), compiled
//!   for the CPU's vectors (the `pool` module).
//! - [`ElementGather`] for tract's `GatherElements` of f32 or uint8 data
//!   (the chosen pixels' features, each point's category's coordinates):
//!   tract looks values up one at a time through a growing vector or
//!   ndarray's coordinates; here each row of indices reads one row of the
//!   data (the `gather` module). Where it gathers a [`DequantizeU8`]'s
//!   output alone (the int8 graph), it gathers the uint8 values and the
//!   gathered ones alone are dequantized.
//! - [`RowGather`] for tract's `Gather` of f32 rows (PointNet++'s
//!   grouping of neighbours' and centroids' features): tract copies each
//!   row with a call to `memcpy`; here rows are copied inline (the
//!   `gather` module).
//! - [`WeightedGather`] for PointNet++'s interpolation of features (a
//!   `Gather` of rows, their products with one weight each and the sum
//!   over the three neighbours, decluttered): tract copies every row out
//!   with a `memcpy` call and makes two more passes over the copies;
//!   here each output row is summed from the data's rows in place, in
//!   tract's order (the `gather` module).
//! - [`SubRepeated`] for tract's `Sub` where the second operand is
//!   repeated along one axis of the first (PointNet++'s grouped features
//!   minus their centroid's, after the first-layer rewrite): tract walks
//!   both through ndarray's generic broadcasting; here each row is one
//!   slice minus another, and the ReLU after it (decluttered, before
//!   tract's code generation) is taken in, and in the int8 graph the
//!   quantization after that (sixteen values a register with AVX-512).
//! - [`PatchesK4`] for tract's `Im2col` and [`PackK4`] for tract's
//!   `OptMatMulPack` where they write the `PackedI8K4` panels of the int8
//!   dot-product kernels (the activations of quantized 3x3 and 1x1
//!   convolutions): tract stores them one byte at a time; here the
//!   image is copied once with its padding around it, and each panel's
//!   blocks of four rows read from it as spans and interleaved in vector
//!   registers, one panel after the other (in two halves inside
//!   [`on_two_threads`]; the `panels` module). With AVX-512 VBMI a
//!   panel's block of four rows is one masked byte permute per 64-byte
//!   load of the copy (strided convolutions, the stem's 7x7); with
//!   AVX-512, where each column's values are contiguous (PointNet++'s
//!   grouped points), a block of 16 columns is one gather.
//! - For tract's `OptMatMul` (every int8 product), the requantization
//!   after the product rounds ties by the rule with the shortest kernel
//!   code where no tie can occur (the `requant` module); tract rounds
//!   ties to even, which costs three times the instructions on aarch64.
//! - [`ProductK4`] for those products that end in uint8, on aarch64 with
//!   the dot-product instructions and on x86 with AVX-512 VNNI,
//!   AVX-VNNI or AVX2: tract
//!   matches every fused operation to every 8 x 8 (or 16 x 16) tile and
//!   stores tiles a byte at a time; here the per-channel constants are
//!   summed once per product and each tile is one SDOT or `vpdpbusd`
//!   loop (with AVX2 alone, `vpmaddwd` of the bytes sign-extended)
//!   followed by one epilogue in vector registers and whole-row
//!   stores (the `product` module); where the next int8 product packs the
//!   output alone, the tiles' words go straight into its panels instead
//!   (tract's pack between them leaves the plan). With AVX2 alone tract's
//!   products read plain int8 panels (one row of 8 bytes per k), and its
//!   kernel for them takes some fifty times the float graph's time:
//!   there the packs, patches and constant weights they read are written
//!   as `PackedI8K4` panels instead, where every reader is a product the
//!   tiles run ([`substitute`]'s first pass).
//! - [`ConvK4`] for a [`PatchesK4`] and the [`ProductK4`] that reads it
//!   alone, where the convolution keeps the image's size (stride 1, the
//!   padding half the dilated kernel) on x86 with AVX-512 VNNI: the
//!   patches of a 3x3 are nine times the image, written and read back;
//!   here the image is copied once into planes of four channels per
//!   position and each tile's block of one tap is one masked load of
//!   them (the `implicit` module).
//! - [`MeanOverAxis`] for tract's `Reduce<Mean>` of one f32 axis (the
//!   estimators' means over the points): tract walks an ndarray view per
//!   output for any axis but the first; here rows are summed as vectors.
//! - Index round trips: tract types the export's batch offsets of point
//!   indices as symbolic dimensions (`TDim`), so each gather's int64
//!   indices are cast to `TDim` and back, even where the offset folded
//!   away (one object): [`substitute`] wires the consumers of such a pair
//!   to the int64 indices themselves (the round trip is exact), and the
//!   casts leave the plan. Where the offsets did not fold away (a batch),
//!   [`substitute_decluttered`] adds them to the int64 indices as int64
//!   (where tract sums them as `TDim`, with both casts).
//! - Quantized 1x1 convolutions of images narrower than a panel (16
//!   columns): tract's code generation makes one product per image row
//!   of them (the pyramid pooling's bottleneck: 12 products of 12
//!   columns an image); [`substitute_decluttered`] reshapes the image's
//!   rows and columns into one axis around the convolution, one product
//!   an image.
//!
//! Inside [`on_two_threads`], [`DirectConv`], [`SparseProduct`],
//! [`SubRepeated`] and [`RowGather`] run their larger passes in two
//! halves ([`ProductK4`] and [`ConvK4`] their tiles, or a product's
//! batches where each is too small to split), the second on the kernels' helper thread (the `helper` module:
//! one thread that spins between the plan's halves rather than being
//! woken for each) and the first on the calling thread, with the values
//! of one thread. tract's own operators stay on the calling thread.
//!
//! A substitute gives the values of what it replaces (tests below, in
//! `panels` and in `requant`), so a graph's checks against ONNX Runtime
//! hold unchanged.
#![deny(unsafe_op_in_unsafe_fn)]

/// `EvalOp` for a stateless substitute of one input whose `run(&TValue)`
/// computes its one output.
macro_rules! eval_by_run {
    ($op:ident) => {
        impl EvalOp for $op {
            tract_onnx::tract_core::op_out_of_plan!();

            fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
                let input = inputs
                    .first()
                    .with_context(|| format!("{}: no input", stringify!($op)))?;
                Ok(tvec!(self.run(input)?.into_tvalue()))
            }
        }
    };
}

/// `EvalOp` for a stateless substitute of two inputs whose
/// `run(&TValue, &TValue)` computes its one output.
macro_rules! eval_by_run_of_two {
    ($op:ident) => {
        impl EvalOp for $op {
            tract_onnx::tract_core::op_out_of_plan!();

            fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
                let (Some(a), Some(b)) = (inputs.first(), inputs.get(1)) else {
                    bail!(
                        "{}: two inputs wanted, {} given",
                        stringify!($op),
                        inputs.len()
                    );
                };
                Ok(tvec!(self.run(a, b)?.into_tvalue()))
            }
        }
    };
}

mod conv;
mod gather;
mod helper;
#[cfg(target_arch = "x86_64")]
mod implicit;
mod interpolation;
pub mod isa;
mod lookup;
mod panels;
mod plan;
mod pool;
mod product;
mod requant;
mod small;
mod strided;
#[cfg(test)]
mod testing;
mod transpose;

pub use conv::{Activation, DirectConv, Layout, Patches};
pub use gather::{ElementGather, RowGather, WeightedGather};
#[cfg(target_arch = "x86_64")]
pub use implicit::ConvK4;
pub use interpolation::{Contracted, SparseProduct};
pub use isa::{Isa, Level, ISTNET_ISA};
pub use lookup::TableConcat;
pub use panels::{PackK4, PatchesK4};
pub use plan::{keep_freed_memory, optimise, optimise_with_kernels, plan, plan_for};
pub use pool::WindowMax;
pub use product::ProductK4;
pub use small::{
    DequantizeU8, MaxOverLastAxis, MeanOverAxis, QuantizeU8, RequantizedSum, SubRepeated,
};
/// The tract these kernels patch, for callers that run their plans.
pub use tract_onnx;

use std::cell::Cell;
use std::collections::HashMap;
use std::ops::Range;

use helper::Helper;
use tract_linalg::mmm::RoundingPolicy;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::{Gather, GatherElements};
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cast::Cast;
use tract_onnx::tract_core::ops::cnn::conv::Im2Col;
use tract_onnx::tract_core::ops::cnn::OptMaxPool;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::ops::konst::Const;
use tract_onnx::tract_core::ops::math::{add, Add};
use tract_onnx::tract_core::ops::matmul::optimized::OptMatMul;
use tract_onnx::tract_core::ops::matmul::pack::OptMatMulPack;
use tract_onnx::tract_core::ops::nn::{Reduce, Reducer};
use tract_onnx::tract_core::ops::quant::{DequantizeLinearF32, OffsetU8asI8, QuantizeLinearU8};

/// Puts the crate's kernels in place of the tract operators they replace:
/// first, at the widened int8 levels, the products of tract's plain int8
/// panels and the nodes that write them ([`panels_retargeted`]); then
/// where they apply (f32 input for [`QuantizeU8`] and [`MeanOverAxis`],
/// uint8 input for [`DequantizeU8`],
/// f32 data for [`ElementGather`] and [`RowGather`] (rows of two values
/// or more), a
/// window over the whole last axis for [`MaxOverLastAxis`], dot-product
/// panels for
/// [`PatchesK4`] and [`PackK4`], one repeated axis for [`SubRepeated`],
/// no possible tie for the requantization rule, and then the level's int8 tiles
/// and a uint8 output for [`ProductK4`]), and skips integer round
/// trips through `TDim`; then makes each [`ProductK4`] and the
/// [`MaxOverLastAxis`] after it one product ([`pool_products`]), and
/// takes tract's offsets of uint8 values into int8, and the packs of
/// products' outputs, into the kernels before them
/// ([`offsets_taken_in`]), and each [`PatchesK4`] into the product that
/// reads it, as a [`ConvK4`], where that runs it; gathers uint8 values
/// before their dequantization ([`ElementGather::before_dequantization`]),
/// and makes each quantization of a concatenation of dequantizations one
/// [`TableConcat`] ([`concats_through_tables`]). Returns how many nodes
/// changed (a skipped round trip counts its second cast; a
/// consumer that cannot be rewired keeps reading the cast, with the same
/// values; a pooled product counts once more).
pub fn substitute(model: &mut TypedModel, isa: Isa) -> usize {
    let mut changed = panels_retargeted(model, isa);
    for id in 0..model.nodes().len() {
        if let Some(op) = replacement(model, model.node(id), isa) {
            model.node_mut(id).op = op;
            changed += 1;
        }
        if let Some(source) = round_trip_source(model, model.node(id)) {
            let successors = model.node(id).outputs[0].successors.clone();
            if successors
                .iter()
                .all(|s| model.add_edge(source, *s).is_ok())
            {
                changed += 1;
            }
        }
    }
    for id in 0..model.nodes().len() {
        let patch = ElementGather::before_dequantization(model, model.node(id));
        // Applied to a copy, so that a patch tract cannot make or apply
        // leaves the model as it was.
        if let Ok(Some(patch)) = patch {
            let mut patched = model.clone();
            if patch.apply(&mut patched).is_ok() {
                *model = patched;
                changed += 1;
            }
        }
    }
    let pooled = pool_products(model);
    let offsets = offsets_taken_in(model);
    #[cfg(target_arch = "x86_64")]
    let offsets = offsets + implicit::patches_taken_in(model, isa);
    changed + pooled + offsets + concats_through_tables(model, isa)
}

/// Where `isa` runs widened int8 products ([`Isa::widened_int8`]),
/// tract's products read its plain int8 panels, which the tiles do not.
/// Puts a [`ProductK4`] in place of each product that it would replace
/// were its inputs `PackedI8K4` panels ([`ProductK4::retargeted`]), where
/// each input's node is an `OptMatMulPack`, an `Im2Col` or a `Const` that
/// the crate writes in those panels instead ([`retargeted_producer`]) and
/// that only such products read; puts those nodes' replacements in their
/// place, with their output facts. Returns how many nodes changed.
fn panels_retargeted(model: &mut TypedModel, isa: Isa) -> usize {
    if !isa.widened_int8() {
        return 0;
    }
    // Each product's replacement and its inputs' nodes.
    let mut products: HashMap<usize, (ProductK4, Vec<usize>)> = HashMap::new();
    for node in model.nodes() {
        let Some(product) = node.op_as::<OptMatMul>() else {
            continue;
        };
        let ties_up = requant::tie_free_by(model, node, product, RoundingPolicy::PlusInf);
        let op = ties_up.as_ref().unwrap_or(product);
        let Some(replacement) = ProductK4::retargeted(model, node, op, isa) else {
            continue;
        };
        let inputs = replacement
            .input_slots()
            .filter_map(|slot| node.inputs.get(slot));
        let inputs = inputs.map(|input| input.node).collect();
        products.insert(node.id, (replacement, inputs));
    }
    let mut producers = HashMap::new();
    for &id in products.values().flat_map(|(_, inputs)| inputs) {
        if let Some(replacement) = retargeted_producer(model, id, isa) {
            producers.insert(id, replacement);
        }
    }
    // Drop the products with an input whose node stays, and the nodes
    // read by a node that is no such product, until none changes.
    loop {
        let feeds_others = |id: &usize| {
            model.node(*id).outputs[0]
                .successors
                .iter()
                .any(|s| !products.contains_key(&s.node))
        };
        let before = (producers.len(), products.len());
        producers.retain(|id, _| !feeds_others(id));
        products.retain(|_, (_, inputs)| inputs.iter().all(|i| producers.contains_key(i)));
        if (producers.len(), products.len()) == before {
            break;
        }
    }
    let changed = producers.len() + products.len();
    for (id, (op, fact)) in producers {
        let node = model.node_mut(id);
        node.op = op;
        node.outputs[0].fact = fact;
    }
    for (id, (product, _)) in products {
        model.node_mut(id).op = Box::new(product);
    }
    changed
}

/// The node `id` with the [`PackK4`] or [`PatchesK4`] that writes
/// `PackedI8K4` panels in place of its tract's plain ones (or, for a
/// `Const` of them, the `Const` of them packed again), and its output
/// fact; none where it is an output of `model`.
fn retargeted_producer(
    model: &TypedModel,
    id: usize,
    isa: Isa,
) -> Option<(Box<dyn TypedOp>, TypedFact)> {
    let node = model.node(id);
    let [output] = node.outputs.as_slice() else {
        return None;
    };
    if model.outputs.contains(&OutletId::new(id, 0)) {
        return None;
    }
    let inputs = model.node_input_facts(id).ok()?;
    let input = inputs.first();
    let op: Box<dyn TypedOp> = if let Some(pack) = node.op_as::<OptMatMulPack>() {
        Box::new(PackK4::retargeted(pack, input?, &output.fact, isa)?)
    } else if let Some(im2col) = node.op_as::<Im2Col>() {
        Box::new(PatchesK4::retargeted(im2col, input?, &output.fact, isa)?)
    } else if node.op_is::<Const>() {
        Box::new(product::constant_packed_again(&output.fact, isa)?)
    } else {
        return None;
    };
    let fact = op.output_facts(&inputs).ok()?.into_iter().next()?;
    Some((op, fact))
}

/// Puts a [`TableConcat`] in place of each [`QuantizeU8`] of a
/// concatenation of [`DequantizeU8`]s of uint8 tensors, where `isa` has
/// vector lookups ([`TableConcat::replacing`]), reading the
/// dequantizations' inputs; the concatenation, and each dequantization
/// with no other consumer, are left without any. Returns how many nodes
/// changed.
fn concats_through_tables(model: &mut TypedModel, isa: Isa) -> usize {
    let mut changed = 0;
    for id in 0..model.nodes().len() {
        let Some((op, inputs)) = TableConcat::replacing(model, model.node(id), isa) else {
            continue;
        };
        model.node_mut(id).op = Box::new(op);
        // Slot 0 replaces the concatenation, each next one is pushed in
        // order: `add_edge` cannot refuse them.
        let rewired = inputs
            .iter()
            .enumerate()
            .all(|(slot, &input)| model.add_edge(input, InletId::new(id, slot)).is_ok());
        changed += usize::from(rewired);
    }
    changed
}

/// Takes each of tract's `OffsetU8asI8` (uint8 values offset by −128 into
/// int8, before tract's int8 products and packs) into the [`ProductK4`],
/// [`QuantizeU8`], [`RequantizedSum`] or [`SubRepeated`] that computes its
/// input, where it is that node's one consumer (neither of them an output
/// of `model`) and its output plain int8: that node then writes the int8
/// values ([`ProductK4::with_int8_output`], [`QuantizeU8::int8`]), and the
/// offset's consumers read them; the offset is left without any. Then
/// each [`PackK4`] of a [`ProductK4`]'s output into the product
/// ([`ProductK4::with_packed_output`]) the same way. Returns how many
/// nodes changed. (Where a consumer cannot be rewired, all keep reading
/// the node taken in, which reads the producer's output as before.)
fn offsets_taken_in(model: &mut TypedModel) -> usize {
    let offsets = taken_into_producers(model, |node, producer| {
        let is_offset = node
            .op_as::<ElementWiseOp>()
            .is_some_and(|op| op.0.downcast_ref::<OffsetU8asI8>().is_some());
        if !is_offset || node.outputs.first()?.fact.datum_type != i8::datum_type() {
            return None;
        }
        let quantize = producer
            .op_as::<ElementWiseOp>()
            .and_then(|op| op.0.downcast_ref::<QuantizeU8>());
        if let Some(product) = producer.op_as::<ProductK4>() {
            Some(Box::new(product.with_int8_output()))
        } else if let Some(sum) = producer.op_as::<RequantizedSum>() {
            Some(Box::new(sum.with_int8_output()))
        } else if let Some(sub) = producer.op_as::<SubRepeated>() {
            Some(Box::new(sub.with_int8_output()?))
        } else {
            let int8 = QuantizeU8 {
                int8: true,
                ..quantize?.clone()
            };
            Some(Box::new(ElementWiseOp(Box::new(int8), None)))
        }
    });
    let packs = taken_into_producers(model, |node, producer| {
        let pack = node.op_as::<PackK4>()?;
        let product = producer.op_as::<ProductK4>()?.with_packed_output(pack)?;
        Some(Box::new(product))
    });
    offsets + packs
}

/// Puts `taken(node, its input's node)`, where it gives an operator, in
/// place of the operator of `node`'s input's node, where `node` is that
/// node's one consumer (but for nodes left without consumers of their
/// own; neither of them an output of `model`) and the
/// operator's output fact is `node`'s: `node`'s consumers then read it,
/// and `node` is left without any. Returns how many nodes changed.
fn taken_into_producers(
    model: &mut TypedModel,
    taken: impl Fn(&TypedNode, &TypedNode) -> Option<Box<dyn TypedOp>>,
) -> usize {
    let mut changed = 0;
    for id in 0..model.nodes().len() {
        let node = model.node(id);
        let (Some(&input), Some(output)) = (node.inputs.first(), node.outputs.first()) else {
            continue;
        };
        let consumer = OutletId::new(id, 0);
        let producer = model.node(input.node);
        // Nodes an earlier change left without consumers read nothing.
        let read = |inlet: &&InletId| {
            let reader = model.node(inlet.node);
            inlet.node == id || reader.outputs.iter().any(|o| !o.successors.is_empty())
        };
        let alone = producer.outputs.len() == 1
            && producer.outputs[0].successors.iter().filter(read).count() == 1
            && !model.outputs.contains(&input)
            && !model.outputs.contains(&consumer);
        let Some(op) = taken(node, producer).filter(|_| alone) else {
            continue;
        };
        let Ok(inputs) = model.node_input_facts(input.node) else {
            continue;
        };
        let inputs: TVec<TypedFact> = inputs.into_iter().cloned().collect();
        let Ok(facts) = op.output_facts(&inputs.iter().collect::<TVec<_>>()) else {
            continue;
        };
        if facts.first() != Some(&output.fact) {
            continue;
        }
        let successors = output.successors.clone();
        let producer = model.node_mut(input.node);
        let fact = std::mem::replace(&mut producer.outputs[0].fact, facts[0].clone());
        let op = std::mem::replace(&mut producer.op, op);
        if successors.iter().all(|s| model.add_edge(input, *s).is_ok()) {
            changed += 1;
            continue;
        }
        // Back as it was, read by the node taken in.
        let producer = model.node_mut(input.node);
        (producer.outputs[0].fact, producer.op) = (fact, op);
        for successor in successors {
            let _ = model.add_edge(consumer, successor);
        }
    }
    changed
}

/// Makes each [`ProductK4`] whose one consumer is a [`MaxOverLastAxis`]
/// (neither of them an output of `model`) the product pooled over that
/// axis ([`ProductK4::with_max_over_last_axis`]), and rewires the
/// maximum's consumers to it; the maximum is left without any. Returns
/// how many products changed. (A consumer that cannot be rewired keeps
/// reading the maximum, now over an axis of one value: the same values.)
fn pool_products(model: &mut TypedModel) -> usize {
    let mut pooled = 0;
    for id in 0..model.nodes().len() {
        let node = model.node(id);
        let Some(&input) = node.inputs.first() else {
            continue;
        };
        let product = model.node(input.node);
        let max = OutletId::new(id, 0);
        let alone = product.outputs.len() == 1
            && product.outputs[0].successors.len() == 1
            && !model.outputs.contains(&input)
            && !model.outputs.contains(&max);
        let Some(op) = product
            .op_as::<ProductK4>()
            .filter(|_| alone && node.op_is::<MaxOverLastAxis>())
            .and_then(ProductK4::with_max_over_last_axis)
        else {
            continue;
        };
        let Ok(facts) = op.output_facts(&[]) else {
            continue;
        };
        let successors = node.outputs[0].successors.clone();
        let product = model.node_mut(input.node);
        product.outputs[0].fact = facts[0].clone();
        product.op = Box::new(op);
        for successor in successors {
            // On failure the consumer keeps reading the maximum.
            let _ = model.add_edge(input, successor);
        }
        pooled += 1;
    }
    pooled
}

/// Puts [`DirectConv`] in place of tract's `Conv` (f32, 3x3, stride 1,
/// the size kept, constant weights) and of tract's f32 products of an
/// input's channels with constant weights (1x1 convolutions, decluttered)
/// and their bias (a sum of such products, which is what tract's declutter
/// makes of a 1x1 convolution over a `Concat`, as one over all their
/// inputs' channels), each with the `Add` of another input (of its
/// output's shape, or one value per channel) and the ReLU or PReLU after
/// it if there are,
/// where this CPU has its vector tiles (x86-64 with AVX2 and FMA); and
/// [`SparseProduct`] in place of tract's f32 products with a constant
/// matrix of at most four nonzero entries per output (the export's
/// bilinear resizing), on x86-64 with AVX2 and FMA and on aarch64 where
/// some output has fewer entries than the contracted length; and, on
/// every CPU,
/// [`WeightedGather`] in place of a `Gather` of rows, their products
/// with weights and the sum over the neighbours, and [`SubRepeated`] with
/// its ReLU in place of such a `Sub` and tract's `Max` with zero after
/// it; and integer indices offset by constants through `TDim` and cast
/// back (a batch's point indices) offset in their own type; and the
/// quantized 1x1 convolutions of images narrower than a panel read over
/// their rows and columns as one axis (`merged_columns`). On a
/// decluttered `model`, before tract's code generation, which makes
/// every convolution and product a dense matrix product. Returns how
/// many nodes changed.
pub fn substitute_decluttered(model: &mut TypedModel, isa: Isa) -> TractResult<usize> {
    let mut changed = 0;
    for id in 0..model.nodes().len() {
        let node = model.node(id);
        let patch = match integer_offsets(model, node)? {
            Some(patch) => Some(patch),
            None => merged_columns(model, node)?,
        };
        if let Some(patch) = patch {
            patch.apply(model)?;
            changed += 1;
        }
    }
    // A patch leaves what fed only the outlet it replaced without
    // consumers: tract's `apply` makes those dummies, which match nothing.
    for id in 0..model.nodes().len() {
        let node = model.node(id);
        let Some(Replacement {
            op,
            inputs,
            replaced,
        }) = decluttered_replacement(model, node, isa)
        else {
            continue;
        };
        let mut patch = TypedModelPatch::new(format!("{} as {}", node.name, op.name()));
        let inputs = inputs
            .iter()
            .map(|input| patch.tap_model(model, *input))
            .collect::<TractResult<TVec<_>>>()?;
        let output = patch.wire_node(&node.name, op, &inputs)?[0];
        patch.shunt_outside(model, replaced, output)?;
        patch.apply(model)?;
        changed += 1;
    }
    Ok(changed)
}

/// Where `node` casts `TDim` values back to the integer type they were
/// cast from, computed from them by additions of constants and changes
/// of axes (the export's batch offsets of a batch's point indices, each
/// object's to its rows of the batch's, which tract types as symbolic
/// dimensions: three passes over the grouping's indices): the patch that computes the same in that type,
/// for `node`'s consumers. The sums are the same where they fit the
/// type (the offsets are below the batch's rows).
fn integer_offsets(model: &TypedModel, node: &TypedNode) -> TractResult<Option<TypedModelPatch>> {
    let Some(back) = node.op_as::<Cast>() else {
        return Ok(None);
    };
    // The constant term of an `Add` and its slot.
    let constant = |add: &TypedNode| -> Option<(usize, Arc<Tensor>)> {
        let is_add = add.op_as::<TypedBinOp>().is_some_and(|op| op.0.is::<Add>());
        let konst = |slot: usize| {
            add.inputs
                .get(slot)
                .and_then(|input| model.outlet_fact(*input).ok()?.konst.clone())
        };
        match (is_add && add.inputs.len() == 2, konst(0), konst(1)) {
            (true, Some(k), None) => Some((0, k)),
            (true, None, Some(k)) => Some((1, k)),
            _ => None,
        }
    };
    // From the cast back to the first cast: the nodes between, last
    // first, each with its constant term if it is an `Add`.
    let mut chain = vec![];
    let mut at = node.inputs.first();
    let source = loop {
        let Some(there) = at.map(|input| model.node(input.node)) else {
            return Ok(None);
        };
        if let Some(cast) = there.op_as::<Cast>() {
            match (cast.to == DatumType::TDim, there.inputs.first()) {
                (true, Some(&source)) => break source,
                _ => return Ok(None),
            }
        }
        let term = constant(there);
        at = match (&term, there.op_is::<AxisOp>()) {
            (_, true) => there.inputs.first(),
            (Some((slot, _)), false) => there.inputs.get(1 - slot),
            (None, false) => None,
        };
        chain.push((there, term));
    };
    let from = model.outlet_fact(source)?.datum_type;
    let adds = chain.iter().filter(|(_, term)| term.is_some()).count();
    let is_output = model.outputs.contains(&OutletId::new(node.id, 0));
    if from != back.to || !from.is_integer() || adds == 0 || is_output {
        return Ok(None);
    }
    let mut patch = TypedModelPatch::new(format!("{} in {from:?}", node.name));
    let mut wire = patch.tap_model(model, source)?;
    for (there, term) in chain.into_iter().rev() {
        wire = match (there.op_as::<AxisOp>(), term) {
            (Some(op), _) => patch.wire_node(&there.name, op.clone(), &[wire])?[0],
            (None, Some((slot, konst))) => {
                let konst = konst.cast_to_dt(from)?.into_owned();
                let konst = patch.add_const(format!("{}.{from:?}", there.name), konst)?;
                let mut inputs = [wire, wire];
                inputs[slot] = konst;
                patch.wire_node(&there.name, add(), &inputs)?[0]
            }
            (None, None) => return Ok(None),
        };
    }
    patch.shunt_outside(model, OutletId::new(node.id, 0), wire)?;
    Ok(Some(patch))
}

/// Where `node` is a quantized `EinSum` (a 1x1 convolution of the int8
/// graph) over an image whose rows are fewer than a panel's 16 columns
/// (the last two axes of its first input are the output's last two, in no
/// other input): the patch that merges rows and columns into one axis, a
/// reshape before and one after. tract's code generation takes one axis
/// as the product's columns and makes the others batches: here one
/// product of rows × columns an image instead of one a row (the pyramid
/// pooling's bottleneck: 12 products of 12 columns, each padded to two
/// panels, an image).
fn merged_columns(model: &TypedModel, node: &TypedNode) -> TractResult<Option<TypedModelPatch>> {
    let Some(op) = node.op_as::<EinSum>().filter(|op| op.q_params.is_some()) else {
        return Ok(None);
    };
    let Some(image) = node.inputs.first() else {
        return Ok(None);
    };
    let Some(shape) = model
        .outlet_fact(*image)?
        .shape
        .as_concrete()
        .map(<[usize]>::to_vec)
    else {
        return Ok(None);
    };
    let (rank, out_rank) = (shape.len(), op.axes.rank(InOut::Out(0)));
    if rank < 2 || out_rank < 2 {
        return Ok(None);
    }
    let (height, width) = (shape[rank - 2], shape[rank - 1]);
    let rows = op.axes.axis((InOut::In(0), rank - 2))?;
    let columns = op.axes.axis((InOut::In(0), rank - 1))?;
    let image_only = |axis: &tract_onnx::tract_core::axes::Axis, at: usize, out_at: usize| {
        axis.inputs[0].as_slice() == [at]
            && axis.outputs[0].as_slice() == [out_at]
            && axis.inputs[1..].iter().all(|slots| slots.is_empty())
    };
    if !image_only(rows, rank - 2, out_rank - 2)
        || !image_only(columns, rank - 1, out_rank - 1)
        || height < 2
        || !(2..16).contains(&width)
    {
        return Ok(None);
    }
    let (sides, merged) = (
        tvec![height.to_dim(), width.to_dim()],
        tvec![(height * width).to_dim()],
    );
    let mut patch = TypedModelPatch::new(format!("{} over rows and columns", node.name));
    let mut inputs = patch.taps(model, &node.inputs)?;
    let merge = AxisOp::Reshape(rank - 2, sides.clone(), merged.clone());
    inputs[0] = patch.wire_node(format!("{}.merge_rows", node.name), merge, &inputs[..1])?[0];
    let einsum = EinSum {
        axes: op.axes.remove_axis(columns.repr)?,
        ..op.clone()
    };
    let product = patch.wire_node(&node.name, einsum, &inputs)?;
    let split = AxisOp::Reshape(out_rank - 2, merged, sides);
    let output = patch.wire_node(format!("{}.split_rows", node.name), split, &product)?[0];
    patch.shunt_outside(model, OutletId::new(node.id, 0), output)?;
    Ok(Some(patch))
}

thread_local! {
    /// Whether this thread is inside [`on_two_threads`].
    static TWO_THREADS: Cell<bool> = const { Cell::new(false) };
}

/// `run` (a plan's run, say) with the crate's kernels on two threads: the
/// calling thread and the kernels' helper thread, to which each kernel of
/// enough work hands half of it (the `helper` module). The values are one
/// thread's, bit for bit. tract's own operators stay on the calling
/// thread: tract's pool gains nothing on this graph's small products,
/// and its threads, woken for each, take the helper's core, so the crate
/// builds tract without it (its `multithread-mm` feature is the
/// `tract_check` example's alone, for comparison). The helper spins a
/// while after each half (the `helper` module's `SPIN`), so a run keeps
/// the second core busy that long after its last split node, then sleeps
/// until the next run.
pub fn on_two_threads<R>(run: impl FnOnce() -> R) -> R {
    /// Puts back the setting it replaced, however `run` ends.
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            TWO_THREADS.set(self.0);
        }
    }
    let _restore = Restore(TWO_THREADS.replace(true));
    run()
}

/// Whether the kernels split their work here ([`on_two_threads`]).
fn on_two() -> bool {
    TWO_THREADS.get()
}

/// Output values below which [`in_halves`] makes one pass: the pyramid
/// pooling's resizing, 18,432 values, still takes 0.55 of one thread's
/// time split.
const SPLIT_VALUES: usize = 1 << 14;

/// `pass(units, ys)` over the `ys.len() / per_unit` units of `ys`
/// (`per_unit` values each, written from the inputs of the same units
/// alone): in two halves of whole units at once ([`at_once`]) inside
/// [`on_two_threads`] where `ys` holds at least [`SPLIT_VALUES`] values,
/// else in one pass here; the values are the same either way.
fn in_halves<T: Send>(
    ys: &mut [T],
    per_unit: usize,
    pass: impl Fn(Range<usize>, &mut [T]) -> TractResult<()> + Sync,
) -> TractResult<()> {
    let units = ys.len() / per_unit.max(1);
    if on_two() && units > 1 && ys.len() >= SPLIT_VALUES {
        let first = units / 2;
        let (a, b) = ys.split_at_mut(first * per_unit);
        return at_once(|| pass(0..first, a), || pass(first..units, b));
    }
    pass(0..units, ys)
}

/// `here` on this thread and `there` on the kernels' helper thread, at
/// once, inside [`on_two_threads`] (where the helper's thread started);
/// else one after the other here.
fn at_once(
    here: impl FnOnce() -> TractResult<()>,
    there: impl FnOnce() -> TractResult<()> + Send,
) -> TractResult<()> {
    match on_two().then(Helper::get).flatten() {
        Some(helper) => {
            let (first, second) = helper.at_once(here, there);
            first.and(second)
        }
        None => here().and_then(|()| there()),
    }
}

/// An operator for a decluttered model: what it reads and the outlet it
/// replaces (the last of the nodes it takes in).
pub(crate) struct Replacement<Op> {
    pub(crate) op: Op,
    pub(crate) inputs: TVec<OutletId>,
    pub(crate) replaced: OutletId,
}

impl<Op: TypedOp> Replacement<Op> {
    /// The same, its operator boxed.
    fn boxed(self) -> Replacement<Box<dyn TypedOp>> {
        Replacement {
            op: Box::new(self.op),
            inputs: self.inputs,
            replaced: self.replaced,
        }
    }
}

/// Links each of an optimised `model`'s convolutions to the next one its
/// plan runs, whose weights it prefetches while it runs (see
/// [`DirectConv`]): the graph's weights come from memory, layer by layer.
pub fn prefetch_weights(model: &mut TypedModel) -> TractResult<()> {
    conv::prefetch_next(model)
}

/// The crate's operator for `node` of a decluttered `model`, if it has
/// one.
fn decluttered_replacement(
    model: &TypedModel,
    node: &TypedNode,
    isa: Isa,
) -> Option<Replacement<Box<dyn TypedOp>>> {
    if let Some(found) = WeightedGather::replacing(model, node, isa) {
        return Some(found.boxed());
    }
    if let Some(found) = SubRepeated::with_relu(model, node) {
        return Some(found.boxed());
    }
    if let Some(found) = SubRepeated::quantized(model, node, isa) {
        return Some(found.boxed());
    }
    if let Some(found) = DequantizeU8::with_activation(model, node, isa) {
        return Some(found.boxed());
    }
    if let Some(found) = RequantizedSum::replacing(model, node, isa) {
        return Some(found.boxed());
    }
    if isa.avx2() {
        if let Some(found) = conv::replacing(model, node, isa) {
            return Some(found.boxed());
        }
    }
    let product = node
        .op_as::<EinSum>()
        .filter(|_| isa.avx2() || isa.neon())?;
    let (op, input) = SparseProduct::replacing(model, node, product, isa)?;
    // tract's NEON products outrun these sums where no term is zero (the
    // three-coordinate products).
    if isa.neon() && !op.skips_terms() {
        return None;
    }
    Some(Replacement {
        op: Box::new(op),
        inputs: tvec![input],
        replaced: OutletId::new(node.id, 0),
    })
}

/// The value of `node`'s input `input` in `model` where it is a constant,
/// cast to `T`, with its shape.
fn constant_input<T: Datum>(
    model: &TypedModel,
    node: &TypedNode,
    input: usize,
) -> Option<(TVec<usize>, Vec<T>)> {
    let fact = model.outlet_fact(*node.inputs.get(input)?).ok()?;
    let konst = fact.konst.as_ref()?;
    let values = konst.cast_to::<T>().ok()?;
    let values = values.try_as_plain_ram().ok()?;
    Some((konst.shape().into(), values.as_slice::<T>().ok()?.to_vec()))
}

/// Where `node` is a cast back to the type its input was cast from (to
/// `TDim`, from an integer type) and not a model output: the outlet
/// before the first cast.
fn round_trip_source(model: &TypedModel, node: &TypedNode) -> Option<OutletId> {
    let back = node.op_as::<Cast>()?;
    let there = model.node(node.inputs.first()?.node);
    let source = *there.inputs.first()?;
    let from = model.outlet_fact(source).ok()?.datum_type;
    let is_output = model.outputs.contains(&OutletId::new(node.id, 0));
    (there.op_as::<Cast>()?.to == DatumType::TDim
        && from == back.to
        && from.is_integer()
        && !is_output)
        .then_some(source)
}

/// The crate's operator for `node` of `model`, if it has one.
fn replacement(model: &TypedModel, node: &TypedNode, isa: Isa) -> Option<Box<dyn TypedOp>> {
    if let Some(product) = node.op_as::<OptMatMul>() {
        // ProductK4 rounds ties up: any rule's values where none occurs.
        let ties_up = requant::tie_free_by(model, node, product, RoundingPolicy::PlusInf);
        let op = ties_up.as_ref().unwrap_or(product);
        if let Some(op) = ProductK4::replacing(model, node, op, isa) {
            return Some(Box::new(op));
        }
        return requant::tie_free(model, node, product).map(|op| Box::new(op) as Box<dyn TypedOp>);
    }
    let input = model.outlet_fact(*node.inputs.first()?).ok()?;
    if let Some(reduce) = node.op_as::<Reduce>() {
        let &[axis] = reduce.axes.as_slice() else {
            return None;
        };
        (reduce.reducer == Reducer::Mean && input.datum_type == f32::datum_type())
            .then(|| Box::new(MeanOverAxis { axis }) as Box<dyn TypedOp>)
    } else if let Some(op) = node.op_as::<TypedBinOp>() {
        let b = model.outlet_fact(*node.inputs.get(1)?).ok()?;
        SubRepeated::replacing(op, input, b).map(|op| Box::new(op) as Box<dyn TypedOp>)
    } else if let Some(op) = node.op_as::<GatherElements>() {
        ElementGather::replacing(op, input).map(|op| Box::new(op) as Box<dyn TypedOp>)
    } else if let Some(op) = node.op_as::<Gather>() {
        RowGather::replacing(op, input).map(|op| Box::new(op) as Box<dyn TypedOp>)
    } else if let Some(im2col) = node.op_as::<Im2Col>() {
        let output = &node.outputs.first()?.fact;
        PatchesK4::replacing(im2col, input, output, isa).map(|op| Box::new(op) as Box<dyn TypedOp>)
    } else if let Some(pack) = node.op_as::<OptMatMulPack>() {
        let output = &node.outputs.first()?.fact;
        PackK4::replacing(pack, input, output, isa).map(|op| Box::new(op) as Box<dyn TypedOp>)
    } else if let Some(op) = node.op_as::<DequantizeLinearF32>() {
        let kernel = DequantizeU8 {
            scale: op.scale,
            zero_point: op.zero_point,
            activation: Activation::None,
            isa,
        };
        (input.datum_type == u8::datum_type())
            .then(|| Box::new(ElementWiseOp(Box::new(kernel), None)) as Box<dyn TypedOp>)
    } else if let Some(op) = node.op_as::<ElementWiseOp>() {
        let q = op.0.downcast_ref::<QuantizeLinearU8>()?;
        let kernel = QuantizeU8 {
            multiplier: q.scale,
            zero_point: q.zero_point,
            int8: false,
            isa,
        };
        (input.datum_type == f32::datum_type())
            .then(|| Box::new(ElementWiseOp(Box::new(kernel), op.1)) as Box<dyn TypedOp>)
    } else {
        let pool = node.op_as::<OptMaxPool>()?;
        if MaxOverLastAxis::replaces(pool, input) {
            Some(Box::new(MaxOverLastAxis))
        } else {
            WindowMax::replacing(pool, input, isa).map(|op| Box::new(op) as Box<dyn TypedOp>)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::quant::quantize_linear_u8;

    /// Hand-derived: multiplier 1, zero point 128, at every level; fifteen
    /// values, so that over fifteen 32-value blocks each value takes every
    /// position of a vector block, then a tail after the blocks.
    #[test]
    fn rounds_ties_to_even_and_saturates() {
        let xs = [
            0.5,
            1.5,
            2.5,
            3.5,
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
            128, 130, 130, 132, 128, 126, 126, 128, 254, 255, 0, 0, 255, 0, 128,
        ];
        let n = 15 * 32 + 5;
        let xs: Vec<f32> = xs.iter().copied().cycle().take(n).collect();
        let want: Vec<u8> = want.iter().copied().cycle().take(n).collect();
        for isa in Isa::supported() {
            let q = QuantizeU8 {
                multiplier: 1.0,
                zero_point: 128,
                int8: false,
                isa,
            };
            let mut ys = vec![0u8; n];
            q.run(&xs, &mut ys);
            assert_eq!(ys, want, "{isa}");
        }
    }

    /// tract's output of a model of `op` alone on `input`, and at every
    /// level the output with the substitute (one node changed, a `kind`).
    fn alone_at_every_level(
        op: impl Into<Box<dyn TypedOp>>,
        input: &Tensor,
        kind: &str,
    ) -> TractResult<(TValue, Vec<(Isa, TValue)>)> {
        let mut model = TypedModel::default();
        let source = model.add_source("x", input.datum_type().fact(input.shape()))?;
        let out = model.wire_node("op", op, &[source])?;
        model.select_output_outlets(&out)?;
        let run = |model: TypedModel| -> TractResult<TValue> {
            let mut outputs = model.into_runnable()?.run(tvec!(input.clone().into()))?;
            outputs.pop().context("no output")
        };
        let want = run(model.clone())?;
        let mut got = vec![];
        for isa in Isa::supported() {
            let mut ours = model.clone();
            assert_eq!(substitute(&mut ours, isa), 1, "{isa}");
            assert_eq!(ours.node(1).op.name(), kind);
            got.push((isa, run(ours)?));
        }
        Ok((want, got))
    }

    /// Every value of a dense grid, ties included, against tract's own
    /// operator, through the graph substitution.
    #[test]
    fn substitute_matches_tract_quantize_linear() -> TractResult<()> {
        let xs: Vec<f32> = (-40_000..40_007).map(|i| i as f32 * 0.0125).collect();
        let input = tensor1(&xs);
        for (scale, zero_point) in [(0.1f32, 0u8), (0.05, 128), (0.0173, 3), (2.0, 255)] {
            let tract_op = quantize_linear_u8(scale.recip(), zero_point);
            let (want, got) = alone_at_every_level(tract_op, &input, "QuantizeU8")?;
            for (isa, got) in got {
                assert_eq!(got.datum_type(), u8::datum_type());
                assert_eq!(
                    got.try_as_plain_ram()?.as_slice::<u8>()?,
                    want.try_as_plain_ram()?.as_slice::<u8>()?,
                    "{isa}: scale {scale} zero point {zero_point}"
                );
            }
        }
        Ok(())
    }

    /// Every uint8 value, at lengths that leave tails after the vector
    /// blocks, against tract's own `DequantizeLinearF32`, through the
    /// graph substitution, at every level; an int8 input left to tract.
    #[test]
    fn substitute_matches_tract_dequantize_linear() -> TractResult<()> {
        for (len, scale, zero_point) in
            [(256 * 3 + 7, 0.0711f32, 128), (53, 2.5, 0), (16, 1e-3, 255)]
        {
            let xs: Vec<u8> = (0..len).map(|i| (i * 89 % 256) as u8).collect();
            let op = DequantizeLinearF32 { scale, zero_point };
            let (want, got) = alone_at_every_level(op, &tensor1(&xs), "DequantizeU8")?;
            for (isa, got) in got {
                assert_eq!(
                    got.try_as_plain_ram()?.as_slice::<f32>()?,
                    want.try_as_plain_ram()?.as_slice::<f32>()?,
                    "{isa}: {len} values, scale {scale}, zero point {zero_point}"
                );
            }
        }
        let mut model = TypedModel::default();
        let source = model.add_source("x", i8::fact([8]))?;
        let op = DequantizeLinearF32 {
            scale: 0.5,
            zero_point: 3,
        };
        model.wire_node("dq", op, &[source])?;
        assert_eq!(substitute(&mut model, Isa::best()), 0, "int8 input");
        Ok(())
    }

    /// tract's outputs of `model` run on `inputs` against the outputs at
    /// every level of `model` decluttered with the substitutes (bit for
    /// bit), the last node of which `taken` checks (its message `case`).
    fn decluttered_at_every_level(
        model: &TypedModel,
        inputs: TVec<TValue>,
        case: &str,
        taken: impl Fn(&TypedNode) -> bool,
    ) -> TractResult<()> {
        let want = model.clone().into_optimized()?.into_runnable()?;
        let want = want.run(inputs.clone())?;
        for isa in Isa::supported() {
            let mut ours = model.clone().into_decluttered()?;
            substitute_decluttered(&mut ours, isa)?;
            let last = ours.node(ours.outputs[0].node);
            assert!(taken(last), "{case} at {isa}: {last}");
            let got = ours
                .into_optimized()?
                .into_runnable()?
                .run(inputs.clone())?;
            let bytes = |t: &TValue| t.try_as_plain_ram().map(|t| t.as_bytes().to_vec());
            assert_eq!(got[0].datum_type(), want[0].datum_type(), "{case} at {isa}");
            assert_eq!(bytes(&got[0])?, bytes(&want[0])?, "{case} at {isa}");
        }
        Ok(())
    }

    /// A ReLU and a PReLU of one slope after a dequantization, as the
    /// export writes them (tract's `Max` and `Min` with zero, the second
    /// times the slope, their sum): taken into [`DequantizeU8`] on the
    /// decluttered graph at every level, tract's values bit for bit over
    /// every uint8 value and a tail after the vector blocks; a sum of both
    /// clips without the slope is left to tract.
    #[test]
    fn takes_the_activation_after_dequantize() -> TractResult<()> {
        use tract_onnx::tract_core::ops::math::{max, min, mul};
        let shape = [2, 3, 5, 7];
        let xs: Vec<u8> = (0..210).map(|i| (i * 89 % 256) as u8).collect();
        let input = Tensor::from_shape(&shape, &xs)?;
        let cases = [
            ("relu", Some(Activation::Relu)),
            ("prelu", Some(Activation::PRelu { slope: 0.3 })),
            ("clips", None),
        ];
        for (case, wanted) in cases {
            let mut model = TypedModel::default();
            let source = model.add_source("x", u8::fact(shape))?;
            let op = DequantizeLinearF32 {
                scale: 0.0711,
                zero_point: 131,
            };
            let x = model.wire_node("dq", op, &[source])?[0];
            let zero = model.add_const("zero", tensor4(&[[[[0.0f32]]]]))?;
            let positive = model.wire_node("max", max(), &[x, zero])?;
            let y = if case == "relu" {
                positive
            } else {
                let mut negative = model.wire_node("min", min(), &[x, zero])?[0];
                if case == "prelu" {
                    let slope = model.add_const("slope", tensor4(&[[[[0.3f32]]]]))?;
                    negative = model.wire_node("mul", mul(), &[negative, slope])?[0];
                }
                model.wire_node("add", add(), &[positive[0], negative])?
            };
            model.select_output_outlets(&y)?;
            let inputs = tvec![input.clone().into_tvalue()];
            decluttered_at_every_level(&model, inputs, case, |last| {
                let taken = last
                    .op_as::<ElementWiseOp>()
                    .and_then(|op| op.0.downcast_ref::<DequantizeU8>())
                    .map(|op| op.activation);
                taken == wanted
            })?;
        }
        Ok(())
    }

    /// A dequantization, the `Add` of an f32 addend (one value per row, or
    /// one per value with a NaN among them), a ReLU, a PReLU or none, then
    /// a quantization, as the export writes them: one [`RequantizedSum`]
    /// on the decluttered graph at every level, tract's bytes (rows of 37
    /// values: two blocks of sixteen and a tail); shapes it does not take
    /// refused with an error naming them.
    #[test]
    fn requantizes_a_sum_after_a_dequantization() -> TractResult<()> {
        use tract_onnx::tract_core::ops::math::{max, min, mul};
        let shape = [2, 3, 37];
        let n = shape.iter().product::<usize>();
        let xs: Vec<u8> = (0..n).map(|i| (i * 89 % 256) as u8).collect();
        let x = Tensor::from_shape(&shape, &xs)?;
        let mut values: Vec<f32> = (0..n).map(|i| (i % 23) as f32 * 0.37 - 4.0).collect();
        values[40] = f32::NAN;
        let same = Tensor::from_shape(&shape, &values)?;
        let per_row = Tensor::from_shape(&[2, 3, 1], &[-3.0f32, -1.5, 0.0, 0.25, 2.0, 7.5])?;
        for activation in ["none", "relu", "prelu"] {
            for addend in [&per_row, &same] {
                let case = format!("{activation}, addend {:?}", addend.shape());
                let mut model = TypedModel::default();
                let source = model.add_source("x", u8::fact(shape))?;
                let other = model.add_source("addend", f32::fact(addend.shape()))?;
                let op = DequantizeLinearF32 {
                    scale: 0.0711,
                    zero_point: 131,
                };
                let dequantized = model.wire_node("dq", op, &[source])?[0];
                let mut y = model.wire_node("add", add(), &[dequantized, other])?[0];
                let zero = model.add_const("zero", tensor3(&[[[0.0f32]]]))?;
                if activation != "none" {
                    let positive = model.wire_node("max", max(), &[y, zero])?[0];
                    y = if activation == "relu" {
                        positive
                    } else {
                        let slope = model.add_const("slope", tensor3(&[[[0.3f32]]]))?;
                        let negative = model.wire_node("min", min(), &[y, zero])?[0];
                        let negative = model.wire_node("mul", mul(), &[negative, slope])?[0];
                        model.wire_node("prelu", add(), &[positive, negative])?[0]
                    };
                }
                let y = model.wire_node("q", quantize_linear_u8(1.0 / 0.043, 17), &[y])?;
                model.select_output_outlets(&y)?;
                let inputs = tvec![x.clone().into_tvalue(), addend.clone().into_tvalue()];
                decluttered_at_every_level(&model, inputs, &case, |last| {
                    last.op.name() == "RequantizedSum"
                })?;
            }
        }
        let op = RequantizedSum {
            dequantize: DequantizeU8 {
                scale: 0.5,
                zero_point: 3,
                activation: Activation::None,
                isa: Isa::best(),
            },
            activation: Activation::Relu,
            quantize: QuantizeU8 {
                multiplier: 2.0,
                zero_point: 0,
                int8: false,
                isa: Isa::best(),
            },
        };
        let wrong = Tensor::zero::<f32>(&[2, 1, 37])?;
        let error = op
            .run(&x, &wrong)
            .err()
            .context("an addend of the wrong shape")?;
        assert!(format!("{error}").contains("[2, 1, 37]"), "{error}");
        Ok(())
    }

    /// tract's `Reduce<Mean>` of one axis, optimised, against the
    /// substitute: every axis of a rank-3 tensor, the export's shapes (512
    /// points' coordinates, 256 channels of 512 points), rows that are no
    /// multiple of the eight lanes; and by hand, the mean of 1 to 4.
    #[test]
    fn substitute_matches_tract_mean() -> TractResult<()> {
        let cases: [(&[usize], usize); 7] = [
            (&[4, 5, 6], 0),
            (&[4, 5, 6], 1),
            (&[4, 5, 6], 2),
            (&[1, 512, 3], 1),
            (&[256, 512], 1),
            (&[3, 17], 1),
            (&[2, 1, 9], 1),
        ];
        for (shape, axis) in cases {
            let n: usize = shape.iter().product();
            let xs = testing::values(n, 6);
            let input = Tensor::from_shape(shape, &xs)?;
            let mut model = TypedModel::default();
            let source = model.add_source("x", f32::fact(shape))?;
            let mean = Reduce::new(tvec![axis], Reducer::Mean);
            let out = model.wire_node("mean", mean, &[source])?;
            model.select_output_outlets(&out)?;
            let model = model.into_optimized()?;
            let want = model
                .clone()
                .into_runnable()?
                .run(tvec!(input.clone().into()))?;
            let mut ours = model;
            assert_eq!(
                substitute(&mut ours, Isa::best()),
                1,
                "{shape:?} axis {axis}"
            );
            let got = ours.into_runnable()?.run(tvec!(input.into()))?;
            testing::assert_close(&got[0], &want[0], 1e-6, &format!("{shape:?} axis {axis}"))?;
        }
        let mean = MeanOverAxis { axis: 0 }.run(&tensor1(&[1.0f32, 2.0, 3.0, 4.0]))?;
        assert_eq!(mean.try_as_plain_ram()?.as_slice::<f32>()?, [2.5]);
        let wrong = MeanOverAxis { axis: 1 }.run(&tensor1(&[1.0f32]));
        assert!(wrong.is_err_and(|e| e.to_string().contains("[1]")));
        Ok(())
    }

    /// tract's own max pool, optimised (`OptMaxPool`), against the
    /// substitute, on the (1, K) windows of the export: values with ties,
    /// NaN and infinities for f32, the whole range for u8 and i8.
    #[test]
    fn substitute_matches_tract_max_pool() -> TractResult<()> {
        let (c, m) = (3, 5);
        for (dt, k) in [
            (DatumType::F32, 16),
            (DatumType::F32, 11),
            (DatumType::U8, 32),
            (DatumType::U8, 16),
            (DatumType::U8, 5),
            (DatumType::I8, 9),
            (DatumType::I8, 16),
        ] {
            let n = 2 * c * m * k;
            let ints: Vec<i32> = (0..n as i32).map(|i| (i * 7919 + 13) % 251 - 125).collect();
            let input = match dt {
                DatumType::F32 => {
                    let mut xs: Vec<f32> = ints.iter().map(|&i| i as f32 * 0.25).collect();
                    xs[3] = f32::NAN;
                    xs[k + 1] = f32::INFINITY;
                    xs[2 * k..3 * k].fill(f32::NEG_INFINITY);
                    xs[3 * k..4 * k].fill(f32::NAN);
                    tensor1(&xs)
                }
                DatumType::U8 => {
                    tensor1(&ints.iter().map(|&i| (i + 125) as u8).collect::<Vec<_>>())
                }
                _ => tensor1(&ints.iter().map(|&i| i as i8).collect::<Vec<_>>()),
            }
            .into_shape(&[2, c, m, k])?;
            let mut model = TypedModel::default();
            let source = model.add_source("x", dt.fact([2, c, m, k]))?;
            let pool = MaxOverLastAxis::tract_pool(c, k);
            let out = model.wire_node("pool", pool, &[source])?;
            model.select_output_outlets(&out)?;
            let mut model = model.into_optimized()?;
            let want = model
                .clone()
                .into_runnable()?
                .run(tvec!(input.clone().into()))?;
            assert_eq!(substitute(&mut model, Isa::best()), 1, "{dt:?} k {k}");
            let got = model.into_runnable()?.run(tvec!(input.clone().into()))?;
            assert_eq!(got[0].shape(), &[2, c, m, 1]);
            assert_eq!(got[0].datum_type(), dt);
            // Equal values (a NaN-only row gives the type's lowest in both).
            match dt {
                DatumType::F32 => assert_eq!(
                    got[0].try_as_plain_ram()?.as_slice::<f32>()?,
                    want[0].try_as_plain_ram()?.as_slice::<f32>()?
                ),
                DatumType::U8 => assert_eq!(
                    got[0].try_as_plain_ram()?.as_slice::<u8>()?,
                    want[0].try_as_plain_ram()?.as_slice::<u8>()?
                ),
                _ => assert_eq!(
                    got[0].try_as_plain_ram()?.as_slice::<i8>()?,
                    want[0].try_as_plain_ram()?.as_slice::<i8>()?
                ),
            }
        }
        Ok(())
    }

    /// tract's own `Sub`, optimised, against the substitute: the repeated
    /// axis first, in the middle (the export's grouped points) and last,
    /// with NaN, infinities and signed zeros. A scalar `b` (tract's plan
    /// has its own kernel for it) is left to tract.
    #[test]
    fn substitute_matches_tract_sub() -> TractResult<()> {
        use tract_onnx::tract_core::ops::math::sub;
        for (a_shape, b_shape, substituted) in [
            (vec![2, 5, 7, 16], vec![2, 5, 1, 16], 1),
            (vec![4, 3, 5], vec![1, 3, 5], 1),
            (vec![3, 4, 5], vec![3, 4, 1], 1),
            (vec![6, 9], vec![6, 1], 1),
            (vec![6, 9], vec![1, 1], 0),
        ] {
            let values = |shape: &[usize], seed: usize| -> TractResult<Tensor> {
                tensor1(&special_values(shape.iter().product(), seed)).into_shape(shape)
            };
            let (a, b) = (values(&a_shape, 1)?, values(&b_shape, 5)?);
            let mut model = TypedModel::default();
            let x = model.add_source("a", f32::fact(&a_shape))?;
            let y = model.add_source("b", f32::fact(&b_shape))?;
            let out = model.wire_node("sub", sub(), &[x, y])?;
            model.select_output_outlets(&out)?;
            let mut model = model.into_optimized()?;
            let inputs = tvec!(a.into_tvalue(), b.into_tvalue());
            let want = model.clone().into_runnable()?.run(inputs.clone())?;
            assert_eq!(
                substitute(&mut model, Isa::best()),
                substituted,
                "{a_shape:?} - {b_shape:?}"
            );
            let got = model.into_runnable()?.run(inputs)?;
            let bits = |t: &Tensor| -> TractResult<Vec<u32>> {
                let plain = t.try_as_plain_ram()?;
                Ok(plain
                    .as_slice::<f32>()?
                    .iter()
                    .map(|v| v.to_bits())
                    .collect())
            };
            assert_eq!(got[0].shape(), &a_shape[..]);
            assert_eq!(bits(&got[0])?, bits(&want[0])?, "{a_shape:?} - {b_shape:?}");
        }
        Ok(())
    }

    /// `n` values in [-39, 39), a NaN first, an infinity in the middle
    /// and a negative zero last.
    fn special_values(n: usize, seed: usize) -> Vec<f32> {
        let mut v: Vec<f32> = (0..n)
            .map(|i| ((i * 7919 + seed) % 211) as f32 * 0.37 - 39.0)
            .collect();
        v[0] = f32::NAN;
        v[n / 2] = f32::INFINITY;
        v[n - 1] = -0.0;
        v
    }

    /// A `Sub` of a repeated row followed by tract's `Max` with zero
    /// (decluttered) becomes one [`SubRepeated`] with its ReLU, with
    /// tract's values (NaN, infinities and a negative zero among them);
    /// left to tract with another floor or where the differences are read
    /// elsewhere too.
    #[test]
    fn takes_the_relu_after_sub() -> TractResult<()> {
        use tract_onnx::tract_core::ops::math::{add, max, sub};
        for (floor, read_twice, taken) in [
            (0.0f32, false, true),
            (0.5, false, false),
            (0.0, true, false),
        ] {
            let case = format!("max with {floor}, read twice {read_twice}");
            let (a_shape, b_shape) = ([6, 5, 8], [6, 1, 8]);
            let a = Tensor::from_shape(&a_shape, &special_values(240, 1))?;
            let b = Tensor::from_shape(&b_shape, &special_values(48, 5))?;
            let mut model = TypedModel::default();
            let x = model.add_source("a", f32::fact(a_shape))?;
            let y = model.add_source("b", f32::fact(b_shape))?;
            let difference = model.wire_node("sub", sub(), &[x, y])?;
            let zero = model.add_const("floor", tensor3(&[[[floor]]]))?;
            let relu = model.wire_node("relu", max(), &[difference[0], zero])?;
            let out = if read_twice {
                model.wire_node("add", add(), &[relu[0], difference[0]])?
            } else {
                relu
            };
            model.select_output_outlets(&out)?;
            let found = testing::against_tract(model, tvec!(a.into_tvalue(), b.into_tvalue()))?;
            let fused = found
                .model
                .nodes()
                .iter()
                .any(|node| node.op_as::<SubRepeated>().is_some_and(|op| op.relu));
            assert_eq!(fused, taken, "{case}");
            testing::assert_close(&found.ours, &found.tract, 0.0, &case)?;
        }
        Ok(())
    }

    /// A `Sub` of a repeated row, tract's `Max` with zero and a
    /// quantization after them (decluttered): one [`SubRepeated`] with its
    /// ReLU and the quantization at every level, tract's bytes (NaN and
    /// infinities among the values; rows of two vector blocks, with a
    /// tail and without).
    #[test]
    fn quantizes_the_differences() -> TractResult<()> {
        for row in [40, 32] {
            quantizes_the_differences_of_rows(row)?;
        }
        Ok(())
    }

    fn quantizes_the_differences_of_rows(row: usize) -> TractResult<()> {
        use tract_onnx::tract_core::ops::math::{max, sub};
        let (a_shape, b_shape) = ([6, 5, row], [6, 1, row]);
        let a = Tensor::from_shape(&a_shape, &special_values(30 * row, 1))?;
        let b = Tensor::from_shape(&b_shape, &special_values(6 * row, 5))?;
        let mut model = TypedModel::default();
        let x = model.add_source("a", f32::fact(a_shape))?;
        let y = model.add_source("b", f32::fact(b_shape))?;
        let difference = model.wire_node("sub", sub(), &[x, y])?;
        let zero = model.add_const("zero", tensor3(&[[[0.0f32]]]))?;
        let relu = model.wire_node("relu", max(), &[difference[0], zero])?;
        let out = model.wire_node("q", quantize_linear_u8(1.0 / 0.021, 9), &relu)?;
        model.select_output_outlets(&out)?;
        let inputs = tvec![a.into_tvalue(), b.into_tvalue()];
        let case = format!("rows of {row}");
        decluttered_at_every_level(&model, inputs, &case, |last| {
            let taken = last.op_as::<SubRepeated>();
            taken.is_some_and(|op| op.relu && op.quantize.is_some())
        })?;
        Ok(())
    }

    /// Hand-derived: rows of three, repeated twice, two outer indices.
    #[test]
    fn sub_repeated_by_hand() -> TractResult<()> {
        let a = tensor1(&[1f32, 2., 3., 4., 5., 6., 10., 20., 30., 40., 50., 60.])
            .into_shape(&[2, 2, 3])?;
        let b = tensor1(&[1f32, 1., 1., 10., 10., 10.]).into_shape(&[2, 1, 3])?;
        let got = SubRepeated {
            axis: 1,
            relu: false,
            quantize: None,
        }
        .run(&a, &b)?;
        let want = [0f32, 1., 2., 3., 4., 5., 0., 10., 20., 30., 40., 50.];
        assert_eq!(got.try_as_plain_ram()?.as_slice::<f32>()?, want);
        let wrong = tensor1(&[1f32; 4]).into_shape(&[2, 1, 2])?;
        let err = SubRepeated {
            axis: 1,
            relu: false,
            quantize: None,
        }
        .run(&a, &wrong)
        .map(|_| ())
        .unwrap_err();
        assert!(
            err.to_string().contains("[2, 2, 3] minus [2, 1, 2]"),
            "{err}"
        );
        // No rows to repeat over: an empty result, no panic.
        let empty = Tensor::zero::<f32>(&[2, 0, 3])?;
        assert_eq!(
            SubRepeated {
                axis: 1,
                relu: false,
                quantize: None,
            }
            .run(&empty, &b)?
            .shape(),
            &[2, 0, 3]
        );
        Ok(())
    }

    /// On two threads ([`on_two_threads`]) the passes of at least
    /// `SPLIT_VALUES` outputs go in two halves ([`in_halves`]) with the
    /// values of one thread bit for bit: the resizing's products of rows
    /// and of columns, the grouped points' subtraction with its ReLU,
    /// the grouping's gathers (three blocks, the second half starting
    /// inside the second), the quantizing and dequantizing borders; an
    /// index outside the axis is the same error.
    #[test]
    fn splits_passes_across_two_threads() -> TractResult<()> {
        let both = |run: &dyn Fn() -> TractResult<Tensor>| -> TractResult<(Tensor, Tensor)> {
            Ok((run()?, on_two_threads(run)?))
        };
        let tensor = |shape: &[usize], seed: usize| {
            Tensor::from_shape(shape, &testing::values(shape.iter().product(), seed))
        };
        let entries = |o: usize, k: usize| {
            if k == o / 2 {
                0.75
            } else if k == o / 2 + 1 {
                0.25
            } else {
                0.0
            }
        };
        let rows =
            SparseProduct::new(Contracted::Rows, 96, 48, entries, Isa::best()).context("rows")?;
        let columns = SparseProduct::new(Contracted::Columns, 96, 48, entries, Isa::best())
            .context("columns")?;
        let (x_rows, x_columns) = (tensor(&[64, 48, 96], 1)?, tensor(&[4096, 48], 2)?);
        let (a, b) = (tensor(&[4, 512, 16, 32], 3)?, tensor(&[4, 512, 1, 32], 4)?);
        let sub = SubRepeated {
            axis: 2,
            relu: true,
            quantize: None,
        };
        let data = tensor(&[3, 500, 16], 5)?;
        let at: Vec<i64> = (0..6001).map(|i| (i * 37 % 1000) as i64 - 500).collect();
        let indices = tensor1(&at);
        let gather = RowGather { axis: 1 };
        // A tail past the halves' blocks of 64 values.
        let floats = tensor(&[7, 10_001], 6)?;
        let quantize = QuantizeU8 {
            multiplier: 40.0,
            zero_point: 128,
            int8: true,
            isa: Isa::best(),
        };
        let bytes: Vec<u8> = (0..70_007).map(|i| (i * 37 % 251) as u8).collect();
        let bytes = tensor1(&bytes);
        let dequantize = DequantizeU8 {
            scale: 0.05,
            zero_point: 100,
            activation: Activation::PRelu { slope: 0.25 },
            isa: Isa::best(),
        };
        let runs: [(&str, &dyn Fn() -> TractResult<Tensor>); 6] = [
            ("rows", &|| rows.run(&x_rows)),
            ("columns", &|| columns.run(&x_columns)),
            ("subtraction", &|| sub.run(&a, &b)),
            ("gather", &|| gather.run(&data, &indices)),
            ("quantize", &|| quantize.eval_out_of_place(&floats, None)),
            ("dequantize", &|| dequantize.eval_out_of_place(&bytes, None)),
        ];
        for (name, run) in runs {
            let (one, two) = both(run)?;
            assert!(one.len() >= SPLIT_VALUES, "{name}: {} values", one.len());
            assert_eq!(one, two, "{name}");
        }
        let mut bad = at.clone();
        bad[5000] = 500;
        let bad = tensor1(&bad);
        let errors = [false, true].map(|two| {
            let run = || gather.run(&data, &bad);
            let result = if two { on_two_threads(run) } else { run() };
            result.map(|_| ()).map_err(|e| e.to_string())
        });
        assert!(
            errors[0]
                .as_ref()
                .is_err_and(|e| e.contains("index 500 at [5000]")),
            "{errors:?}"
        );
        assert_eq!(errors[0], errors[1]);
        Ok(())
    }

    /// A model of int64 indices of `shape` cast to `TDim`, and that cast.
    fn indices_as_tdim(shape: &[usize]) -> TractResult<(TypedModel, OutletId)> {
        let mut model = TypedModel::default();
        let idx = model.add_source("idx", i64::fact(shape))?;
        let cast = Cast {
            to: DatumType::TDim,
        };
        let there = model.wire_node("to_tdim", cast, &[idx])?[0];
        Ok((model, there))
    }

    /// int64 indices cast to `TDim` and back before a gather (the export's
    /// pattern): the gather reads the indices themselves, the casts leave
    /// the plan, the values stay.
    #[test]
    fn skips_index_round_trips() -> TractResult<()> {
        use tract_onnx::tract_core::ops::array::Gather;
        let (mut model, there) = indices_as_tdim(&[2, 3])?;
        let back = model.wire_node("to_i64", Cast { to: DatumType::I64 }, &[there])?;
        let table = model.add_const("table", tensor1(&[10f32, 11., 12., 13., 14.]))?;
        let out = model.wire_node("gather", Gather::new(0), &[table, back[0]])?;
        model.select_output_outlets(&out)?;
        let idx = tensor2(&[[4i64, 0, 2], [1, 1, 3]]);
        let want = model
            .clone()
            .into_runnable()?
            .run(tvec!(idx.clone().into()))?;
        assert_eq!(substitute(&mut model, Isa::best()), 1);
        let plan = model.into_runnable()?;
        let ran: Vec<_> = plan
            .order_without_consts()
            .iter()
            .map(|&n| plan.model().node(n).name.clone())
            .collect();
        assert_eq!(ran, ["idx", "gather"]);
        let got = plan.run(tvec!(idx.into()))?;
        assert_eq!(got[0], want[0]);
        assert_eq!(
            got[0],
            tensor2(&[[14f32, 10., 12.], [11., 11., 13.]]).into_tvalue()
        );
        Ok(())
    }

    /// A batch's int64 indices cast to `TDim`, offset by a constant per
    /// object, flattened and cast back before a gather (the export's
    /// pattern at a batch of three): the gather reads the sum computed in
    /// int64, no `TDim` value is left on its way, and the values are
    /// tract's and the hand-derived ones (object b's index i reads row
    /// 4·b + i).
    #[test]
    fn offsets_indices_in_their_own_type() -> TractResult<()> {
        use tract_onnx::tract_core::ops::array::Gather;
        let (mut model, there) = indices_as_tdim(&[3, 2])?;
        let offsets = tensor2(&[[0i64], [4], [8]])
            .cast_to_dt(DatumType::TDim)?
            .into_owned();
        let offsets = model.add_const("offsets", offsets)?;
        let sum = model.wire_node("offset", add(), &[there, offsets])?;
        let flat = AxisOp::Reshape(0, tvec![3.to_dim(), 2.to_dim()], tvec![6.to_dim()]);
        let flat = model.wire_node("flat", flat, &sum)?;
        let back = model.wire_node("to_i64", Cast { to: DatumType::I64 }, &flat)?;
        let rows: Vec<f32> = (0..12).map(|r| r as f32).collect();
        let table = model.add_const("table", tensor1(&rows))?;
        let out = model.wire_node("gather", Gather::new(0), &[table, back[0]])?;
        model.select_output_outlets(&out)?;
        let idx = tensor2(&[[3i64, 0], [1, 2], [0, 3]]);
        let want = model
            .clone()
            .into_runnable()?
            .run(tvec!(idx.clone().into()))?;
        assert_eq!(substitute_decluttered(&mut model, Isa::best())?, 1);
        let gather = model.node(model.outputs[0].node);
        let mut at = gather.inputs[1];
        while model.node(at.node).op_is::<AxisOp>() {
            at = model.node(at.node).inputs[0];
        }
        let offset = model.node(at.node);
        assert!(
            offset
                .op_as::<TypedBinOp>()
                .is_some_and(|op| op.0.is::<Add>())
                && model.outlet_fact(at)?.datum_type == DatumType::I64
                && offset.inputs.iter().all(|input| model
                    .outlet_fact(*input)
                    .is_ok_and(|f| f.datum_type == DatumType::I64)),
            "{offset}"
        );
        let got = model.into_runnable()?.run(tvec!(idx.into()))?;
        assert_eq!(got[0], want[0]);
        assert_eq!(got[0], tensor1(&[3f32, 0., 5., 6., 8., 11.]).into_tvalue());
        Ok(())
    }

    #[test]
    fn leaves_other_operators() -> TractResult<()> {
        let mut model = TypedModel::default();
        let source = model.add_source("x", f32::fact([4]))?;
        let out = model.wire_node("abs", tract_onnx::tract_core::ops::math::abs(), &[source])?;
        model.select_output_outlets(&out)?;
        assert_eq!(substitute(&mut model, Isa::best()), 0);
        Ok(())
    }
}
