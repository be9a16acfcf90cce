//! tract's int8 products that end in a requantization to uint8, run in
//! one pass per product: [`ProductK4`].
//!
//! tract runs every int8 product of a quantized graph as 8 x 8 (or, on
//! x86 with two AVX-512 FMA units, 16 x 16) tiles of its dot-product
//! kernel, and for each tile matches every fused
//! operation (per-channel constants, the scaling, the output zero point,
//! the clamps, the store) to the tile's pointers, then dispatches them one
//! by one inside the kernel, and stores the tile a byte at a time. On
//! aarch64 that is as many instructions per tile around the products'
//! own as the products of the edge graphs take (their depths are small:
//! 16 to 1152). Here the per-channel constants are summed once per
//! product, and each tile is the same SDOT loop as tract's (two blocks
//! per turn), started from the constants and followed by one epilogue in
//! NEON registers: tract's rounding multiplication in two instructions
//! per four values, saturating narrowings to bytes, the clamps. The
//! tile's lanes run along the output's contiguous axis, so each of its
//! rows is one 8-byte store; where that axis is a batch axis of the
//! product (the grouped points' convolutions, batched over the
//! neighbours), a tile's width of batches' tiles are transposed together
//! and stored as many bytes at a time.
//!
//! On x86 with AVX-512 VNNI the tiles are `vpdpbusd` (unsigned by signed
//! bytes: the lanes' bytes flipped to unsigned, 128 times the rows'
//! column sums taken back out) in zmm registers for 16-column panels and
//! ymm for 8-column ones, with the same requantization in 64-bit lanes;
//! with AVX-VNNI and no AVX-512 (the N100 class), the 8-column tiles in
//! the instruction's VEX form, the bytes made by AVX2's packs. With AVX2
//! and no VNNI (`avx2`, and `avx512` without it), the 8-column tiles'
//! bytes sign-extended to 16 bits and multiplied in pairs (`vpmaddwd`,
//! exact, where `vpmaddubsw` would saturate), twice a float FMA's
//! products an instruction; tract's products there read plain int8
//! panels, which [`retargeted`] names the `PackedI8K4` ones for.
//!
//! Where the product's one consumer is the maximum over its last axis, a
//! batch axis (the grouped points' max pool over their neighbours:
//! [`crate::MaxOverLastAxis`]), the two are one [`ProductK4`]: the
//! requantization never decreases, so the maximum of the requantized
//! values is the requantized maximum of the sums, and each tile takes the
//! maximum of its batches' sums in registers, then requantizes and stores
//! once.

use std::marker::PhantomData;
use std::ops::Range;

use tract_linalg::mmm::{
    EagerPackedInput, MMMInputFormat, MMMInputValue, OutputStoreSpec, PackedMatrixStorage,
    RoundingPolicy,
};
use tract_linalg::pack::{PackedFormat, PackedI8K4};
use tract_linalg::BinOp;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::konst::Const;
use tract_onnx::tract_core::ops::matmul::optimized::{
    MapOutputAxisToInput, MatMulOperand, OptMatMul, ProtoFusedSpec,
};
use tract_onnx::tract_core::ops::matmul::pack::DynPackedExoticFact;
use tract_onnx::tract_core::ops::matmul::ModePicker;
use tract_onnx::tract_core::{as_op, op_as_typed_op, op_out_of_plan};

use super::{at_once, constant_input, on_two};
use crate::panels::{write_block, PanelWriter};
use crate::{Isa, PackK4};
#[cfg(target_arch = "x86_64")]
pub(crate) use x86::conv_tile;

/// Bytes of one block of an `r`-column panel: four k values of each of
/// its columns.
const fn block(r: usize) -> usize {
    4 * r
}

/// Whether `isa` has tiles for panels of `r` columns (the portable tile
/// is for the tests: it runs, slowly, on every CPU).
fn has_tiles(isa: Isa, r: usize) -> bool {
    match r {
        8 => isa.dotprod() || isa.avx_vnni() || isa.avx512_vnni() || isa.widened_int8(),
        16 => isa.avx512_vnni(),
        _ => false,
    }
}

/// One operand's panels: an input of the node (with the mapping of the
/// output's axes to the input's batch axes) or a constant.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Operand {
    Input {
        slot: usize,
        mapping: TVec<(usize, usize)>,
    },
    Const(EagerPackedInput),
}

impl Operand {
    /// The panels of a constant operand: its own, or the constant that
    /// `node`'s input it reads holds (one value for every batch).
    pub(crate) fn constant(
        &self,
        model: &TypedModel,
        node: &TypedNode,
    ) -> Option<EagerPackedInput> {
        match self {
            Operand::Const(value) => Some(value.clone()),
            Operand::Input { slot, .. } => {
                let fact = model.outlet_fact(*node.inputs.get(*slot)?).ok()?;
                let storage = fact.konst.as_ref()?;
                let storage = storage.try_storage_as::<PackedMatrixStorage>().ok()?;
                let [value] = storage.values() else {
                    return None;
                };
                value.downcast_ref::<EagerPackedInput>().cloned()
            }
        }
    }

    fn of(operand: &MatMulOperand, mapping: &MapOutputAxisToInput) -> Option<Operand> {
        Some(match operand {
            MatMulOperand::Input(slot) => Operand::Input {
                slot: *slot,
                mapping: mapping.0.clone(),
            },
            MatMulOperand::Const(value) => {
                Operand::Const(value.downcast_ref::<EagerPackedInput>()?.clone())
            }
        })
    }

    /// The panels for the output coordinates `coords`.
    fn panels<'t>(
        &'t self,
        inputs: &'t [TValue],
        coords: &[usize],
    ) -> TractResult<&'t EagerPackedInput> {
        let value: &dyn MMMInputValue = match self {
            Operand::Const(value) => value,
            Operand::Input { slot, mapping } => {
                let storage = inputs
                    .get(*slot)
                    .with_context(|| format!("ProductK4: no input {slot}"))?
                    .try_storage_as::<PackedMatrixStorage>()
                    .with_context(|| format!("ProductK4: input {slot} is not packed panels"))?;
                let strides = storage.batch_strides();
                let mut flat = 0isize;
                for &(out_axis, in_axis) in mapping {
                    let stride = strides.get(in_axis).with_context(|| {
                        format!("ProductK4: input {slot} has no batch axis {in_axis}")
                    })?;
                    flat += coords[out_axis] as isize * stride;
                }
                let values = storage.values();
                values
                    .get(flat as usize)
                    .with_context(|| {
                        format!(
                            "ProductK4: input {slot} has {} values, {flat} wanted",
                            values.len()
                        )
                    })?
                    .as_ref()
            }
        };
        value
            .downcast_ref::<EagerPackedInput>()
            .context("ProductK4: panels not in eager PackedI8K4 form")
    }
}

/// The largest whole right shift a product here takes (tract's to 62:
/// scales under 2^−23), so that the zero point can join the x86 tiles'
/// rounding constant.
const MAX_SHIFT: u32 = 55;

/// The requantization after the sums, as tract's aarch64 kernel computes
/// it for the rounding rule `PlusInf`: `(2·v·mult + 2^(shift − 1)) >>
/// shift` (the low 32 bits), plus the zero point, clamped to
/// `low..=high`, its low byte stored, `flip` xored into it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Requant {
    mult: i32,
    /// The whole right shift, 33 to [`MAX_SHIFT`] (tract's shift plus 32).
    shift: u32,
    zero_point: i32,
    high: i32,
    low: i32,
    /// 0, or 0x80 where the bytes are offset by −128 into int8 (tract's
    /// `OffsetU8asI8` after the product, taken in:
    /// [`ProductK4::with_int8_output`]).
    flip: u8,
}

impl Requant {
    fn apply(&self, v: i32) -> u8 {
        let doubled = 2 * i128::from(v) * i128::from(self.mult);
        let scaled = ((doubled + (1i128 << (self.shift - 1))) >> self.shift) as i32;
        let byte = scaled
            .wrapping_add(self.zero_point)
            .min(self.high)
            .max(self.low) as u8;
        byte ^ self.flip
    }
}

/// tract's `OptMatMul` of two `PackedI8K4` operands of 8-column panels,
/// ending in a requantization to uint8 (per-row and per-column constants
/// added or subtracted, scaled with ties rounded up, an output zero point,
/// two clamps, one store), for one output shape; the same bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ProductK4 {
    /// The instructions of its tiles.
    pub(crate) isa: Isa,
    /// Columns per panel of both operands, and the tile's width on both
    /// axes: 8 or 16.
    pub(crate) r: usize,
    pub(crate) c_shape: TVec<usize>,
    pub(crate) m_axis: usize,
    pub(crate) n_axis: usize,
    pub(crate) k: usize,
    pub(crate) a: Operand,
    pub(crate) b: Operand,
    /// The sum of the per-row constants (the bias, minus the zero-point
    /// terms), one per row, zeros past m to a whole tile.
    pub(crate) row_offsets: Vec<i32>,
    /// The same per column.
    pub(crate) col_offsets: Vec<i32>,
    /// `row_offsets` less 128 times each row's sum of a constant `a`
    /// (VNNI's tiles flip the lanes' sign bits, and take those sums out
    /// of the rows across them), and the same of `col_offsets` for a
    /// constant `b`: [`Layout`] takes them where that operand is the
    /// tile's rows, so that its tiles need not sum them.
    folded: [Option<Vec<i32>>; 2],
    pub(crate) requant: Requant,
    /// The last axis, a batch axis, where the output is the maximum over
    /// it (that axis of length 1): [`ProductK4::with_max_over_last_axis`].
    pub(crate) max_over: Option<usize>,
    /// The next product's panels, where this writes them in place of its
    /// output: [`ProductK4::with_packed_output`].
    pub(crate) packed: Option<PackK4>,
}

impl ProductK4 {
    /// The replacement for `op`, the operator of `node` in `model`, if its
    /// operands, fused operations and output are the ones this product
    /// runs.
    pub fn replacing(
        model: &TypedModel,
        node: &TypedNode,
        op: &OptMatMul,
        isa: Isa,
    ) -> Option<ProductK4> {
        ProductK4::replacing_where(model, node, op, isa, false)
    }

    /// The replacement for `op` once the producers of its inputs in
    /// tract's plain int8 panels ([`retargeted`]) write `PackedI8K4`
    /// ones: the caller puts those in their place.
    pub(crate) fn retargeted(
        model: &TypedModel,
        node: &TypedNode,
        op: &OptMatMul,
        isa: Isa,
    ) -> Option<ProductK4> {
        ProductK4::replacing_where(model, node, op, isa, true)
    }

    /// The replacement; where `retargeting`, operands in tract's plain
    /// panels too ([`retargeted`]): a constant packed again, an input
    /// read from the producer the caller makes write `PackedI8K4` ones.
    fn replacing_where(
        model: &TypedModel,
        node: &TypedNode,
        op: &OptMatMul,
        isa: Isa,
        retargeting: bool,
    ) -> Option<ProductK4> {
        let c_shape: TVec<usize> = op.c_fact.shape.as_concrete()?.into();
        let (m_axis, n_axis) = (op.c_m_axis?, op.c_n_axis?);
        if op.c_fact.datum_type != DatumType::U8
            || op.mmm.len() != 1
            || !matches!(op.mode_picker, ModePicker::Single)
            || m_axis == n_axis
        {
            return None;
        }
        let (m, n) = (*c_shape.get(m_axis)?, *c_shape.get(n_axis)?);
        let mut specs = op.micro_ops.iter();
        let ProtoFusedSpec::AddMatMul {
            geo,
            a,
            b,
            packings,
        } = specs.next()?
        else {
            return None;
        };
        let [(packing, None)] = packings.as_slice() else {
            return None;
        };
        let (a_format, b_format) = op.mmm[0].packings().get(*packing)?;
        let width = |f: &dyn MMMInputFormat| {
            f.downcast_ref::<PackedI8K4>()
                .map(|f| f.r)
                .or_else(|| retargeted(f, isa).filter(|_| retargeting).map(|f| f.r))
        };
        let r = width(&**a_format)?;
        let k = geo.k.to_usize().ok()?;
        if width(&**b_format) != Some(r) || !has_tiles(isa, r) || k == 0 {
            return None;
        }
        let padded = |len: usize| vec![0i32; len.div_ceil(r) * r];
        let (mut row_offsets, mut col_offsets) = (padded(m), padded(n));
        let mut spec = specs.next()?;
        loop {
            let (slot, bin, map, offsets, len) = match spec {
                ProtoFusedSpec::BinPerRow(slot, bin, map) => (slot, bin, map, &mut row_offsets, m),
                ProtoFusedSpec::BinPerCol(slot, bin, map) => (slot, bin, map, &mut col_offsets, n),
                _ => break,
            };
            let (shape, values) = constant_input::<i32>(model, node, *slot)?;
            if shape.iter().filter(|&&d| d > 1).count() > 1 {
                return None;
            }
            // The same values for every batch: the mapping moves only
            // along the tile's own axes.
            let per_batch = map
                .0
                .iter()
                .any(|&(out, _)| out != m_axis && out != n_axis && c_shape[out] > 1);
            if values.len() != len || per_batch {
                return None;
            }
            for (offset, v) in offsets.iter_mut().zip(values) {
                *offset = match bin {
                    BinOp::Add => offset.wrapping_add(v),
                    BinOp::SubF => offset.wrapping_sub(v),
                    _ => return None,
                };
            }
            spec = specs.next()?;
        }
        let ProtoFusedSpec::Scaler(scaler) = spec else {
            return None;
        };
        let mult = scaler.mult.filter(|&m| m > 0)?;
        let shift = u32::try_from(scaler.shift + 32)
            .ok()
            .filter(|s| (33..=MAX_SHIFT).contains(s))?;
        if scaler.policy != RoundingPolicy::PlusInf {
            return None;
        }
        let byte = |spec: Option<&ProtoFusedSpec>, op: BinOp| -> Option<i32> {
            match spec? {
                ProtoFusedSpec::BinScalar(slot, bin) if *bin == op => {
                    let (_, values) = constant_input::<i32>(model, node, *slot)?;
                    let [v] = values.as_slice() else { return None };
                    (0..=255).contains(v).then_some(*v)
                }
                _ => None,
            }
        };
        let mut next = specs.next();
        let zero_point = match byte(next, BinOp::Add) {
            Some(zp) => {
                next = specs.next();
                zp
            }
            None => 0,
        };
        let high = byte(next, BinOp::Min)?;
        let low = byte(specs.next(), BinOp::Max)?;
        let Some(ProtoFusedSpec::Store(stores)) = specs.next() else {
            return None;
        };
        let [OutputStoreSpec::View {
            m_axis: Some(sm),
            n_axis: Some(sn),
            ..
        }] = stores.as_slice()
        else {
            return None;
        };
        if specs.next().is_some() || (*sm, *sn) != (m_axis, n_axis) {
            return None;
        }
        let in_k4 = |operand: Operand, format: &dyn MMMInputFormat| {
            if format.downcast_ref::<PackedI8K4>().is_some() {
                return Some(operand);
            }
            match operand {
                Operand::Const(value) => Some(Operand::Const(packed_again(&value)?)),
                input => Some(input),
            }
        };
        let (a, b) = (
            in_k4(Operand::of(a, &geo.c_to_a_axis_mapping)?, &**a_format)?,
            in_k4(Operand::of(b, &geo.c_to_b_axis_mapping)?, &**b_format)?,
        );
        let fold = |operand: &Operand, offsets: &[i32]| {
            let value = operand.constant(model, node)?;
            folded_sums(offsets, &value, r, k)
        };
        let folded = [fold(&a, &row_offsets), fold(&b, &col_offsets)];
        Some(ProductK4 {
            isa,
            r,
            m_axis,
            n_axis,
            k,
            a,
            b,
            row_offsets,
            col_offsets,
            folded,
            requant: Requant {
                mult,
                shift,
                zero_point,
                high,
                low,
                flip: 0,
            },
            c_shape,
            max_over: None,
            packed: None,
        })
    }

    /// The node's inputs the operands read (none for a constant one).
    pub(crate) fn input_slots(&self) -> impl Iterator<Item = usize> + '_ {
        [&self.a, &self.b]
            .into_iter()
            .filter_map(|operand| match operand {
                Operand::Input { slot, .. } => Some(*slot),
                Operand::Const(_) => None,
            })
    }

    /// This product with its bytes offset by −128 into int8 (each
    /// uint8 value's sign bit flipped): tract's `OffsetU8asI8` after it,
    /// taken in.
    pub fn with_int8_output(&self) -> ProductK4 {
        let mut op = self.clone();
        op.requant.flip = 0x80;
        op
    }

    /// This product writing the panels `pack` makes of its output
    /// (tract's `OptMatMulPack` after it, taken in), where `pack` packs
    /// the output's matrices along the product's m and n axes (either as
    /// their k), and the output is not pooled: each tile's words go
    /// straight to their places in the panels.
    pub fn with_packed_output(&self, pack: &PackK4) -> Option<ProductK4> {
        let (m, n) = (self.m_axis, self.n_axis);
        let fits = self.max_over.is_none()
            && self.packed.is_none()
            && (pack.packs(&self.c_shape, m, n) || pack.packs(&self.c_shape, n, m));
        fits.then(|| ProductK4 {
            packed: Some(pack.clone()),
            ..self.clone()
        })
    }

    /// This product followed by the maximum over the output's last axis
    /// (kept with length 1), as one product, where that axis is a batch
    /// axis of at most [`MAX_POOLED`] batches and no sum plus constants
    /// can leave i32 (so the maximum of the sums orders them as the
    /// requantized values: the same bytes).
    pub fn with_max_over_last_axis(&self) -> Option<ProductK4> {
        if self.packed.is_some() {
            return None;
        }
        let axis = self.c_shape.len().checked_sub(1)?;
        let batches = self.c_shape[axis];
        let largest = |offsets: &[i32]| offsets.iter().map(|o| i64::from(*o).abs()).max();
        let bound = self.k as i64 * 128 * 128
            + largest(&self.row_offsets).unwrap_or(0)
            + largest(&self.col_offsets).unwrap_or(0);
        let fits = (1..=MAX_POOLED).contains(&batches) && bound <= i64::from(i32::MAX);
        if axis == self.m_axis || axis == self.n_axis || self.max_over.is_some() || !fits {
            return None;
        }
        Some(ProductK4 {
            max_over: Some(axis),
            ..self.clone()
        })
    }

    /// The output's shape: the product's, with the axis of the maximum
    /// of length 1.
    pub(crate) fn output_shape(&self) -> TVec<usize> {
        let mut shape = self.c_shape.clone();
        if let Some(axis) = self.max_over {
            shape[axis] = 1;
        }
        shape
    }

    /// The output for `inputs` (the node's inputs, in order).
    pub fn run(&self, inputs: &[TValue]) -> TractResult<Tensor> {
        match self.r {
            8 => self.run_tiles(inputs, tiles_8(self.isa)),
            16 => self.run_tiles(inputs, tiles_16(self.isa)),
            r => bail!("ProductK4: panels of {r} columns, 8 or 16 wanted"),
        }
    }

    /// The output for `inputs`, in tiles of `R` x `R`.
    fn run_tiles<const R: usize>(&self, inputs: &[TValue], tiles: Tiles<R>) -> TractResult<Tensor> {
        if let Some(pack) = &self.packed {
            return self.run_packed(inputs, tiles, pack);
        }
        let shape = &self.output_shape();
        let stride = |axis: usize| shape[axis + 1..].iter().product::<usize>();
        let (m_stride, n_stride) = (stride(self.m_axis), stride(self.n_axis));
        // The tile's lanes run along the output's contiguous axis where
        // one of its two is, so that each of its rows is one 8-byte store.
        let a_lanes = m_stride == 1 || n_stride != 1;
        let (lane_stride, across_stride) = if a_lanes {
            (m_stride, n_stride)
        } else {
            (n_stride, m_stride)
        };
        let batch_axes: TVec<usize> = (0..shape.len())
            .filter(|&a| a != self.m_axis && a != self.n_axis)
            .collect();
        // Where neither is but a batch axis is, R batches' tiles are
        // computed together and stored transposed: R bytes along that axis
        // at a time (unless the batches are pooled).
        let depth = batch_axes.iter().copied().find(|&a| {
            self.max_over.is_none()
                && lane_stride != 1
                && stride(a) == 1
                && shape[a].is_multiple_of(R)
        });
        let layout = self.layout(tiles, a_lanes, (lane_stride, across_stride));
        // SAFETY: every byte is written: each batch's m x n outputs, once.
        let mut c = unsafe { Tensor::uninitialized::<u8>(shape)? };
        let mut bytes = c.try_as_plain_ram_mut()?;
        let out = bytes.as_slice_mut::<u8>()?;
        let mut coords: TVec<usize> = tvec![0; shape.len()];
        let outer: TVec<usize> = batch_axes
            .iter()
            .copied()
            .filter(|&a| Some(a) != depth && Some(a) != self.max_over)
            .collect();
        let batches = outer.iter().map(|&a| shape[a]).product::<usize>();
        if depth.is_none() && self.max_over.is_none() && self.batches_in_two(batches, R) {
            // Each batch's output at its base, the batches in two halves.
            let mut parts = [(0, Panels::EMPTY, Panels::EMPTY); MAX_POOLED];
            for part in &mut parts[..batches] {
                let base: usize = outer.iter().map(|&a| coords[a] * stride(a)).sum();
                let (lanes, across) = self.operands(inputs, &coords, a_lanes, layout.blocks)?;
                *part = (base, lanes, across);
                next_coords(&mut coords, &outer, shape);
            }
            let output = Output::of(out);
            let half = |range: Range<usize>| {
                for &(base, lanes, across) in &parts[range] {
                    layout.run_at(lanes, across, &output, base)?;
                }
                Ok(())
            };
            at_once(|| half(0..batches / 2), || half(batches / 2..batches))?;
            // SAFETY: int8 has uint8's size, and every byte is an int8 value.
            unsafe { c.set_datum_type(self.output_type()) };
            return Ok(c);
        }
        for _ in 0..batches {
            let base: usize = outer.iter().map(|&a| coords[a] * stride(a)).sum();
            match (depth, self.max_over) {
                (Some(axis), _) => {
                    for first in (0..shape[axis]).step_by(R) {
                        coords[axis] = first;
                        let (l, a) = self.operands(inputs, &coords, a_lanes, layout.blocks)?;
                        let (mut lanes, mut across) = ([l; R], [a; R]);
                        for d in 1..R {
                            coords[axis] = first + d;
                            (lanes[d], across[d]) =
                                self.operands(inputs, &coords, a_lanes, layout.blocks)?;
                        }
                        coords[axis] = 0;
                        layout.run_group(lanes, across, &mut out[base + first..])?;
                    }
                }
                (None, Some(axis)) => {
                    let batches = self.c_shape[axis];
                    ensure!(
                        batches <= MAX_POOLED,
                        "ProductK4: the maximum over {batches} batches, at most {MAX_POOLED}"
                    );
                    let (mut lanes, mut across) =
                        ([Panels::EMPTY; MAX_POOLED], [Panels::EMPTY; MAX_POOLED]);
                    for d in 0..batches {
                        coords[axis] = d;
                        (lanes[d], across[d]) =
                            self.operands(inputs, &coords, a_lanes, layout.blocks)?;
                    }
                    coords[axis] = 0;
                    layout.run_max(&lanes[..batches], &across[..batches], &mut out[base..])?;
                }
                (None, None) => {
                    let (lanes, across) = self.operands(inputs, &coords, a_lanes, layout.blocks)?;
                    layout.run(lanes, across, &mut out[base..])?;
                }
            }
            next_coords(&mut coords, &outer, shape);
        }
        // SAFETY: int8 has uint8's size, and every byte is an int8 value.
        unsafe { c.set_datum_type(self.output_type()) };
        Ok(c)
    }

    /// Whether `batches` batches of this product's tiles (`R` x `R`) run
    /// in two halves at once: two to [`MAX_POOLED`] of them, each too
    /// little work to split ([`SPLIT_BLOCKS`]), all of them enough.
    fn batches_in_two(&self, batches: usize, r: usize) -> bool {
        let (m, n) = (self.c_shape[self.m_axis], self.c_shape[self.n_axis]);
        let per_batch = m.div_ceil(r) * n.div_ceil(r) * self.k.div_ceil(4);
        on_two()
            && (2..=MAX_POOLED).contains(&batches)
            && per_batch < SPLIT_BLOCKS
            && per_batch * batches >= SPLIT_BLOCKS
    }

    /// What the tiles share, with the rows' constants in the lanes where
    /// `a_lanes` (else the columns'), and the `(lane, across)` strides.
    pub(crate) fn layout<const R: usize>(
        &self,
        tiles: Tiles<R>,
        a_lanes: bool,
        (lane_stride, across_stride): (usize, usize),
    ) -> Layout<'_, R> {
        let (lane_offsets, across_offsets, folded) = if a_lanes {
            (&self.row_offsets, &self.col_offsets, &self.folded[1])
        } else {
            (&self.col_offsets, &self.row_offsets, &self.folded[0])
        };
        // Constant rows' sums folded into their constants, where the tiles
        // would take them out and no maximum over batches needs them.
        let (tiles, across_offsets) = match (tiles.folded, folded, self.max_over) {
            (Some(kernel), Some(folded), None) => (Tiles { kernel, ..tiles }, folded),
            _ => (tiles, across_offsets),
        };
        Layout {
            tiles,
            blocks: self.k.div_ceil(4),
            requant: self.requant,
            lane_offsets: lane_offsets.as_chunks().0,
            across_offsets: across_offsets.as_chunks().0,
            lane_stride,
            across_stride,
        }
    }

    /// The panels `pack` makes of the output for `inputs`, each batch's
    /// tiles written into its matrix's panels ([`PackedSink`]).
    fn run_packed<const R: usize>(
        &self,
        inputs: &[TValue],
        tiles: Tiles<R>,
        pack: &PackK4,
    ) -> TractResult<Tensor> {
        let shape = &self.c_shape;
        let stride = |axis: usize| shape[axis + 1..].iter().product::<usize>();
        let a_lanes = stride(self.m_axis) == 1 || stride(self.n_axis) != 1;
        // The panels' words are placed by `PackedSink`, not by strides.
        let layout = self.layout(tiles, a_lanes, (0, 0));
        let k_axis = if pack.packs(shape, self.m_axis, self.n_axis) {
            self.m_axis
        } else {
            self.n_axis
        };
        let mn_axis = self.m_axis + self.n_axis - k_axis;
        let (k, mn) = (shape[k_axis], shape[mn_axis]);
        let writer = PanelWriter::new(pack.format(), k, mn);
        let batch_axes: TVec<usize> = (0..shape.len())
            .filter(|&a| a != self.m_axis && a != self.n_axis)
            .collect();
        let mut coords: TVec<usize> = tvec![0; shape.len()];
        let batches = batch_axes.iter().map(|&a| shape[a]).product::<usize>();
        let k_in_lanes = (k_axis == self.m_axis) == a_lanes;
        // One batch's tiles into its panels (zeroed: the panels' columns
        // past mn and rows past k).
        let run = |lanes: Panels<'_, R>, across: Panels<'_, R>, panels: &mut Tensor| {
            let sink = PackedSink {
                out: Output::of(panels.as_bytes_mut()),
                writer: &writer,
                k_in_lanes,
                k,
                mn,
            };
            layout.run_packed(lanes, across, &sink)
        };
        let mut values: TVec<Box<dyn MMMInputValue>> = tvec!();
        if self.batches_in_two(batches, R) {
            let mut operands = [(Panels::EMPTY, Panels::EMPTY); MAX_POOLED];
            let mut panels = TVec::with_capacity(batches);
            for pair in &mut operands[..batches] {
                *pair = self.operands(inputs, &coords, a_lanes, layout.blocks)?;
                panels.push(writer.buffer(false)?);
                next_coords(&mut coords, &batch_axes, shape);
            }
            let half = batches / 2;
            let (first, second) = panels.split_at_mut(half);
            let part = |operands: &[(Panels<R>, Panels<R>)], panels: &mut [Tensor]| {
                for (&(lanes, across), panels) in operands.iter().zip(panels) {
                    run(lanes, across, panels)?;
                }
                Ok(())
            };
            at_once(
                || part(&operands[..half], first),
                || part(&operands[half..batches], second),
            )?;
            for panels in panels {
                values.push(writer.value(panels)?);
            }
            return Ok(pack.output(values, self.output_type()));
        }
        for _ in 0..batches {
            let (lanes, across) = self.operands(inputs, &coords, a_lanes, layout.blocks)?;
            let mut panels = writer.buffer(false)?;
            run(lanes, across, &mut panels)?;
            values.push(writer.value(panels)?);
            next_coords(&mut coords, &batch_axes, shape);
        }
        Ok(pack.output(values, self.output_type()))
    }

    /// uint8, or int8 where the bytes are flipped into it.
    pub(crate) fn output_type(&self) -> DatumType {
        if self.requant.flip == 0 {
            u8::datum_type()
        } else {
            i8::datum_type()
        }
    }

    /// The panels at `coords` of the operand in a tile's lanes and of the
    /// one across them, each checked against the product's shape.
    fn operands<'t, const R: usize>(
        &'t self,
        inputs: &'t [TValue],
        coords: &[usize],
        a_lanes: bool,
        blocks: usize,
    ) -> TractResult<(Panels<'t, R>, Panels<'t, R>)> {
        let (m, n) = (self.c_shape[self.m_axis], self.c_shape[self.n_axis]);
        let a = Panels::checked(self.a.panels(inputs, coords)?, "a", m, self.k, blocks)?;
        let b = Panels::checked(self.b.panels(inputs, coords)?, "b", n, self.k, blocks)?;
        Ok(if a_lanes { (a, b) } else { (b, a) })
    }
}

/// The next batch's coordinates along `axes` (row-major, the last the
/// fastest), back to zeros after the last.
fn next_coords(coords: &mut [usize], axes: &[usize], shape: &[usize]) {
    for &axis in axes.iter().rev() {
        coords[axis] += 1;
        if coords[axis] < shape[axis] {
            return;
        }
        coords[axis] = 0;
    }
}

/// The `PackedI8K4` panels the crate writes in place of `format`,
/// tract's plain int8 panels of 8 columns (k rows of 8 bytes), where
/// `isa` runs widened products ([`Isa::widened_int8`]): tract's products
/// read those there, its kernel for them being far slower than the tiles.
pub(crate) fn retargeted(format: &dyn MMMInputFormat, isa: Isa) -> Option<PackedI8K4> {
    let plain = format.downcast_ref::<PackedFormat>()?;
    (isa.widened_int8() && plain.dt == DatumType::I8 && plain.r == 8)
        .then(|| PackedI8K4::new(plain.r))
}

/// A constant in tract's plain int8 panels ([`retargeted`]) as
/// `PackedI8K4` panels of as many columns.
fn packed_again(value: &EagerPackedInput) -> Option<EagerPackedInput> {
    let plain = value.fact.format.downcast_ref::<PackedFormat>()?;
    let (k, mn, r) = (value.fact.k, value.mn, plain.r);
    let bytes = value.packed.as_bytes();
    let mut values = vec![0i8; k * mn];
    for (row, values) in values.chunks_exact_mut(mn.max(1)).enumerate() {
        for (column, v) in values.iter_mut().enumerate() {
            let at = (column / r) * value.panel_bytes + row * r + column % r;
            *v = *bytes.get(at)? as i8;
        }
    }
    let matrix = tract_ndarray::Array2::from_shape_vec((k, mn), values).ok()?;
    let packed = PackedI8K4::new(r)
        .prepare_one(&matrix.into_tensor(), 0, 1)
        .ok()?;
    packed.downcast_ref::<EagerPackedInput>().cloned()
}

/// A constant of tract's plain int8 panels ([`retargeted`]) as one of
/// `PackedI8K4` panels, from the fact of the `Const` that holds it.
pub(crate) fn constant_packed_again(fact: &TypedFact, isa: Isa) -> Option<Const> {
    let packed = fact.exotic_fact()?.downcast_ref::<DynPackedExoticFact>()?;
    let [format] = packed.packers.as_slice() else {
        return None;
    };
    let format = retargeted(&**format, isa)?;
    let storage = fact
        .konst
        .as_ref()?
        .try_storage_as::<PackedMatrixStorage>()
        .ok()?;
    let values = storage
        .values()
        .iter()
        .map(|value| {
            let value = packed_again(value.downcast_ref::<EagerPackedInput>()?)?;
            Some(Box::new(value) as Box<dyn MMMInputValue>)
        })
        .collect::<Option<TVec<_>>>()?;
    let tensor = PackedMatrixStorage::new_batched(storage.batch_shape(), values)
        .into_tensor(fact.datum_type);
    let fact = DynPackedExoticFact {
        k: packed.k.clone(),
        mn: packed.mn.clone(),
        packers: vec![Box::new(format)],
    };
    Const::new_with_exotic_fact(tensor.into_arc_tensor(), Box::new(fact)).ok()
}

/// `offsets` (one per column of `value`, padded to whole panels) less 128
/// times each column's sum over `k` of `value`'s int8 panels (`r`
/// columns each).
fn folded_sums(offsets: &[i32], value: &EagerPackedInput, r: usize, k: usize) -> Option<Vec<i32>> {
    let bytes = value.packed.as_bytes();
    let mut folded = offsets.to_vec();
    for (j, offset) in folded.iter_mut().enumerate().take(value.mn) {
        let panel = bytes.get((j / r) * value.panel_bytes..)?;
        let mut sum = 0i32;
        for b in 0..k.div_ceil(4) {
            let at = b * 4 * r + (j % r) * 4;
            for &v in panel.get(at..at + 4)? {
                sum += i32::from(v as i8);
            }
        }
        *offset = offset.wrapping_sub(sum.wrapping_mul(128));
    }
    Some(folded)
}

/// One operand's panels of `R` columns for one batch, checked to hold
/// `mn` columns of `blocks` blocks.
#[derive(Clone, Copy)]
pub(crate) struct Panels<'t, const R: usize> {
    bytes: &'t [u8],
    panel_bytes: usize,
    mn: usize,
    len: usize,
}

impl<'t, const R: usize> Panels<'t, R> {
    /// No panel: a placeholder in arrays of panels.
    const EMPTY: Panels<'t, R> = Panels {
        bytes: &[],
        panel_bytes: 0,
        mn: 0,
        len: 0,
    };

    fn checked(
        value: &'t EagerPackedInput,
        what: &str,
        mn: usize,
        k: usize,
        blocks: usize,
    ) -> TractResult<Panels<'t, R>> {
        let bytes = value.packed.as_bytes();
        let len = blocks * block(R);
        let format = value.fact.format.downcast_ref::<PackedI8K4>();
        ensure!(
            format.is_some_and(|f| f.r == R),
            "ProductK4: operand {what} in {:?}, PackedI8K4 panels of {R} columns wanted",
            value.fact.format
        );
        ensure!(
            value.mn == mn
                && value.fact.k == k
                && value.panel_bytes >= len
                && bytes.len() >= mn.div_ceil(R) * value.panel_bytes,
            "ProductK4: operand {what} holds {} x {} in panels of {} bytes ({} in all), \
             {k} x {mn} wanted",
            value.fact.k,
            value.mn,
            value.panel_bytes,
            bytes.len()
        );
        Ok(Panels {
            bytes,
            panel_bytes: value.panel_bytes,
            mn,
            len,
        })
    }

    /// Panel `p`'s blocks.
    fn panel(&self, p: usize) -> &'t [u8] {
        &self.bytes[p * self.panel_bytes..][..self.len]
    }

    #[cfg(target_arch = "x86_64")]
    /// `mn` columns whose tiles read elsewhere ([`crate::ConvK4`]): their
    /// count and the valid columns of each panel, no bytes.
    pub(crate) fn columns(mn: usize) -> Panels<'t, R> {
        Panels {
            mn,
            ..Panels::EMPTY
        }
    }

    fn count(&self) -> usize {
        self.mn.div_ceil(R)
    }

    /// How many of panel `p`'s columns exist.
    fn valid(&self, p: usize) -> usize {
        (self.mn - p * R).min(R)
    }
}

/// What a product's tiles share: the kernels, the depth in blocks, the
/// requantization, the constants of the lanes' and of the rows' columns,
/// and the strides of both in the output.
pub(crate) struct Layout<'t, const R: usize> {
    tiles: Tiles<R>,
    blocks: usize,
    pub(crate) requant: Requant,
    /// One tile's constants per chunk.
    pub(crate) lane_offsets: &'t [[i32; R]],
    pub(crate) across_offsets: &'t [[i32; R]],
    lane_stride: usize,
    across_stride: usize,
}

impl<const R: usize> Layout<'_, R> {
    /// The tile of lane panel `lp` and row panel `ap`, into `tile`.
    fn tile(&self, lanes: &[u8], across: &[u8], lp: usize, ap: usize, tile: &mut [[u8; R]; R]) {
        (self.tiles.kernel)(
            lanes,
            across,
            self.blocks,
            &self.lane_offsets[lp],
            &self.across_offsets[ap],
            &self.requant,
            tile,
        )
    }

    /// One batch's tiles into `out` (from the batch's first output).
    fn run(&self, lanes: Panels<R>, across: Panels<R>, out: &mut [u8]) -> TractResult<()> {
        self.run_at(lanes, across, &Output::of(out), 0)
    }

    /// One batch's tiles into `out` from `base` (the batch's first
    /// output), which no other thread writes meanwhile.
    fn run_at(
        &self,
        lanes: Panels<R>,
        across: Panels<R>,
        out: &Output,
        base: usize,
    ) -> TractResult<()> {
        self.store_at(&lanes, &across, 1, out, base, |lp, ap, tile| {
            self.tile(lanes.panel(lp), across.panel(ap), lp, ap, tile)
        })
    }

    /// One batch's tiles into the next product's panels, `sink`.
    fn run_packed(
        &self,
        lanes: Panels<R>,
        across: Panels<R>,
        sink: &PackedSink,
    ) -> TractResult<()> {
        self.in_two(lanes.count(), across.count(), 1, |lps, aps| {
            let mut tile = [[0u8; R]; R];
            for lp in lps {
                for ap in aps.clone() {
                    self.tile(lanes.panel(lp), across.panel(ap), lp, ap, &mut tile);
                    // SAFETY: tile (lp, ap)'s words, which no other part
                    // writes (`in_two`).
                    unsafe { sink.put(lp, ap, &tile) };
                }
            }
        })
    }

    /// The maximum over batches of their tiles (`lanes[d]` and
    /// `across[d]` batch d's panels) into `out` (from the output's
    /// first value).
    fn run_max(
        &self,
        lanes: &[Panels<R>],
        across: &[Panels<R>],
        out: &mut [u8],
    ) -> TractResult<()> {
        let (Some(first_lanes), Some(first_across)) = (lanes.first(), across.first()) else {
            bail!("ProductK4: the maximum over no batch");
        };
        self.store(
            first_lanes,
            first_across,
            lanes.len(),
            out,
            |lp, ap, tile| {
                let mut pairs = lanes
                    .iter()
                    .zip(across)
                    .map(|(l, a)| (l.panel(lp), a.panel(ap)));
                (self.tiles.max_kernel)(
                    &mut pairs,
                    self.blocks,
                    &self.lane_offsets[lp],
                    &self.across_offsets[ap],
                    &self.requant,
                    tile,
                )
            },
        )
    }

    /// The tiles `tile(lane panel, row panel, into)` makes for every pair
    /// of the panels of `lanes` and `across` (`per_pair` tiles' work
    /// each), into `out` (from the output's first value): each row of a
    /// tile one store where the lanes are contiguous, else a byte at a
    /// time.
    pub(crate) fn store(
        &self,
        lanes: &Panels<R>,
        across: &Panels<R>,
        per_pair: usize,
        out: &mut [u8],
        tile: impl Fn(usize, usize, &mut [[u8; R]; R]) + Sync,
    ) -> TractResult<()> {
        self.store_at(lanes, across, per_pair, &Output::of(out), 0, tile)
    }

    /// [`store`](Self::store) into `out` from `base`, whose outputs no
    /// other thread writes meanwhile.
    fn store_at(
        &self,
        lanes: &Panels<R>,
        across: &Panels<R>,
        per_pair: usize,
        out: &Output,
        first: usize,
        tile: impl Fn(usize, usize, &mut [[u8; R]; R]) + Sync,
    ) -> TractResult<()> {
        self.in_two(lanes.count(), across.count(), per_pair, |lps, aps| {
            let mut values = [[0u8; R]; R];
            for lp in lps {
                let valid_lanes = lanes.valid(lp);
                for ap in aps.clone() {
                    tile(lp, ap, &mut values);
                    let base = first + lp * R * self.lane_stride + ap * R * self.across_stride;
                    let valid_rows = across.valid(ap);
                    // SAFETY (both writes): the outputs of lane panel lp
                    // and row panel ap, which no other part writes
                    // (`in_two`).
                    if self.lane_stride == 1 && valid_lanes == R && valid_rows == R {
                        unsafe { out.write_rows(base, self.across_stride, &values) };
                        continue;
                    }
                    for (j, row) in values.iter().enumerate().take(valid_rows) {
                        let at = base + j * self.across_stride;
                        for (i, v) in row.iter().enumerate().take(valid_lanes) {
                            unsafe {
                                out.write(at + i * self.lane_stride, std::slice::from_ref(v))
                            };
                        }
                    }
                }
            }
        })
    }

    /// `R` batches' tiles, consecutive along a contiguous output axis,
    /// into `out` (from the first batch's first output): for each row and
    /// lane of a tile, the `R` batches' values are one store.
    fn run_group(
        &self,
        lanes: [Panels<R>; R],
        across: [Panels<R>; R],
        out: &mut [u8],
    ) -> TractResult<()> {
        let out = Output::of(out);
        self.in_two(lanes[0].count(), across[0].count(), R, |lps, aps| {
            let mut tiles = [[[0u8; R]; R]; R];
            let mut by_lane = [[0u8; R]; R];
            for lp in lps {
                let valid_lanes = lanes[0].valid(lp);
                for ap in aps.clone() {
                    for (d, tile) in tiles.iter_mut().enumerate() {
                        self.tile(lanes[d].panel(lp), across[d].panel(ap), lp, ap, tile);
                    }
                    let base = lp * R * self.lane_stride + ap * R * self.across_stride;
                    let starts = (0..R).map(|j| (j, base + j * self.across_stride));
                    for (j, at) in starts.take(across[0].valid(ap)) {
                        (self.tiles.transpose)(std::array::from_fn(|d| &tiles[d][j]), &mut by_lane);
                        // SAFETY (both writes): as in `store`.
                        if valid_lanes == R {
                            unsafe { out.write_rows(at, self.lane_stride, &by_lane) };
                            continue;
                        }
                        for (i, depth) in by_lane.iter().enumerate().take(valid_lanes) {
                            unsafe { out.write(at + i * self.lane_stride, depth) };
                        }
                    }
                }
            }
        })
    }

    /// `part(lane panels, row panels)` over all `lanes` x `across` panel
    /// pairs (`per_pair` tiles each): in two parts at once, halves of the
    /// longer of the two ranges, inside [`crate::on_two_threads`] where
    /// the tiles hold at least [`SPLIT_BLOCKS`] blocks, else in one.
    /// Different panels' tiles write different outputs, so the parts
    /// share no output byte.
    fn in_two(
        &self,
        lanes: usize,
        across: usize,
        per_pair: usize,
        part: impl Fn(Range<usize>, Range<usize>) + Sync,
    ) -> TractResult<()> {
        let longer = lanes.max(across);
        if !on_two() || longer < 2 || lanes * across * per_pair * self.blocks < SPLIT_BLOCKS {
            part(0..lanes, 0..across);
            return Ok(());
        }
        let half = longer / 2;
        let (first, second) = if lanes >= across {
            ((0..half, 0..across), (half..lanes, 0..across))
        } else {
            ((0..lanes, 0..half), (0..lanes, half..across))
        };
        let part = &part;
        at_once(
            || {
                part(first.0, first.1);
                Ok(())
            },
            || {
                part(second.0, second.1);
                Ok(())
            },
        )
    }
}

/// Batches a product pools at most ([`ProductK4::with_max_over_last_axis`]):
/// the export's neighbour counts are 8 to 64.
const MAX_POOLED: usize = 64;

/// Tile blocks (one block: four k values of a tile) below which a
/// product's batch is one part ([`Layout::in_two`]): a hand-over to the
/// helper thread costs about as much as a few hundred.
const SPLIT_BLOCKS: usize = 4096;

/// One matrix's panels of the next product (`PackedI8K4` of k rows and
/// mn columns: two of the product's output axes), into which tiles are
/// written: each column's four values of a block one word
/// ([`PanelWriter::word`]).
struct PackedSink<'a> {
    out: Output<'a>,
    writer: &'a PanelWriter<'a>,
    /// Whether the tiles' lanes run along k (else along mn).
    k_in_lanes: bool,
    k: usize,
    mn: usize,
}

impl PackedSink<'_> {
    /// Tile (lane panel `lp`, row panel `ap`)'s values at their words.
    /// Where all of the tile's rows and lanes exist: with k in the lanes,
    /// each tile row's words as they are; with mn in the lanes and the
    /// tile inside one panel, each four rows interleaved into one block
    /// ([`write_block`]). Else value by value (rows past k, which the
    /// tile does not hold, stay zero).
    ///
    /// # Safety
    /// No other thread writes these words meanwhile.
    unsafe fn put<const R: usize>(&self, lp: usize, ap: usize, tile: &[[u8; R]; R]) {
        let (first_row, first_column) = if self.k_in_lanes {
            (lp * R, ap * R)
        } else {
            (ap * R, lp * R)
        };
        let rows = first_row..(first_row + R).min(self.k);
        let columns = first_column..(first_column + R).min(self.mn);
        let whole = rows.len() == R && columns.len() == R;
        let r = self.writer.columns();
        if whole && self.k_in_lanes {
            // Column m's words of consecutive blocks are a block (4·r
            // bytes) apart, consecutive columns of one panel a word.
            let first = self.writer.word(first_column, first_row / 4);
            let one_panel = first_column % r + R <= r;
            for (j, values) in tile.iter().enumerate() {
                let start = match one_panel {
                    true => first + 4 * j,
                    false => self.writer.word(first_column + j, first_row / 4),
                };
                let (words, _) = values.as_chunks::<4>();
                for (q, word) in words.iter().enumerate() {
                    // SAFETY: the caller's guarantee; `write` checks the
                    // bounds.
                    unsafe { self.out.write(start + 4 * r * q, word) };
                }
            }
            return;
        }
        if whole && r.is_multiple_of(R) {
            let mut block = [0u8; 64];
            for (q, four) in tile.as_chunks::<4>().0.iter().enumerate() {
                let block = &mut block[..4 * R];
                write_block(four.each_ref(), block);
                let at = self.writer.word(first_column, first_row / 4 + q);
                // SAFETY: as above; the tile's R columns are consecutive
                // words of one panel (it starts at a multiple of R, which
                // divides the panel's columns).
                unsafe { self.out.write(at, block) };
            }
            return;
        }
        for column in columns {
            for row in rows.clone() {
                let (i, j) = (row - first_row, column - first_column);
                let value = if self.k_in_lanes {
                    tile[j][i]
                } else {
                    tile[i][j]
                };
                let at = self.writer.word(column, row / 4) + row % 4;
                // SAFETY: as above.
                unsafe { self.out.write(at, std::slice::from_ref(&value)) };
            }
        }
    }
}

/// The output bytes of a batch, written by the tiles of one or two parts
/// at once ([`Layout::in_two`]) through a pointer: each part writes bytes
/// no other part reads or writes.
struct Output<'a> {
    ptr: *mut u8,
    len: usize,
    bytes: PhantomData<&'a mut [u8]>,
}

// SAFETY: an `Output` is the exclusive borrow of its bytes, shared only by
// the parts of one `in_two`, whose writes are disjoint (`write`'s
// contract).
unsafe impl Send for Output<'_> {}
unsafe impl Sync for Output<'_> {}

impl<'a> Output<'a> {
    fn of(bytes: &'a mut [u8]) -> Output<'a> {
        Output {
            ptr: bytes.as_mut_ptr(),
            len: bytes.len(),
            bytes: PhantomData,
        }
    }

    /// `values` at `at`, checked to lie within the bytes.
    ///
    /// # Safety
    /// No other thread reads or writes these bytes meanwhile.
    unsafe fn write(&self, at: usize, values: &[u8]) {
        assert!(
            at <= self.len && values.len() <= self.len - at,
            "ProductK4: output {at}..{} of {}",
            at + values.len(),
            self.len
        );
        // SAFETY: within the borrowed bytes (checked), not shared (the
        // caller's guarantee).
        unsafe {
            self.ptr
                .add(at)
                .copy_from_nonoverlapping(values.as_ptr(), values.len())
        };
    }

    /// Row j of `rows` at `at + j * stride`, all checked at once to lie
    /// within the bytes.
    ///
    /// # Safety
    /// As [`write`](Self::write).
    unsafe fn write_rows<const R: usize>(&self, at: usize, stride: usize, rows: &[[u8; R]; R]) {
        let end = (R - 1)
            .checked_mul(stride)
            .and_then(|last| last.checked_add(at)?.checked_add(R));
        assert!(
            end.is_some_and(|end| end <= self.len),
            "ProductK4: output rows of {R} from {at}, {stride} apart, of {}",
            self.len
        );
        for (j, row) in rows.iter().enumerate() {
            // SAFETY: row j's bytes end at or before `end`, within the
            // borrowed bytes (checked); not shared (the caller's
            // guarantee).
            unsafe {
                self.ptr
                    .add(at + j * stride)
                    .cast::<[u8; R]>()
                    .write_unaligned(*row)
            };
        }
    }
}

/// `rows` transposed into `out`: `out[i][d] = rows[d][i]`, value by
/// value.
fn transpose<const R: usize>(rows: [&[u8; R]; R], out: &mut [[u8; R]; R]) {
    for (i, row) in out.iter_mut().enumerate() {
        for (d, v) in row.iter_mut().enumerate() {
            *v = rows[d][i];
        }
    }
}

/// A tile's kernel: into the last argument, `tile[j][i]` from the sum
/// over k of column i of `lanes` times column j of `across` (the first
/// `blocks` blocks of one panel each; both slices hold them), plus
/// `lane_offsets[i]` and `across_offsets[j]`, requantized.
type TileKernel<const R: usize> =
    fn(&[u8], &[u8], usize, &[i32; R], &[i32; R], &Requant, &mut [[u8; R]; R]);

/// A tile's kernel pooled over batches: into the last argument,
/// `tile[j][i]` from the largest over the pairs of panels (each batch's
/// lanes' and rows', at least one pair) of the sum over k of column i of
/// the lanes' times column j of the rows', plus `lane_offsets[i]` and
/// `across_offsets[j]`, requantized.
type MaxTileKernel<const R: usize> = fn(
    &mut dyn Iterator<Item = (&[u8], &[u8])>,
    usize,
    &[i32; R],
    &[i32; R],
    &Requant,
    &mut [[u8; R]; R],
);

/// A transposition of `R` batches' rows, into the second argument.
type Transpose<const R: usize> = fn([&[u8; R]; R], &mut [[u8; R]; R]);

/// The kernels of `R` x `R` tiles: the tile, the tile pooled over
/// batches, and the transposition of `R` batches' rows.
#[derive(Clone, Copy)]
pub(crate) struct Tiles<const R: usize> {
    kernel: TileKernel<R>,
    /// The tile for constant rows whose column sums are folded into the
    /// rows' constants, where the kernel takes them out itself (VNNI).
    folded: Option<TileKernel<R>>,
    max_kernel: MaxTileKernel<R>,
    transpose: Transpose<R>,
}

/// The [`Tiles`] of the x86 tile module `x86::$module` and the
/// transposition `$transpose`, made only where the CPU has the module's
/// features: the kernels' `unsafe` blocks rest on the caller's check.
#[cfg(target_arch = "x86_64")]
macro_rules! x86_tiles {
    ($module:ident, $transpose:expr) => {
        Tiles {
            // SAFETY: the CPU has the module's features (the caller's
            // `Isa`, which exists only where it has: `Isa::new`).
            kernel: |lanes, across, blocks, per_lane, per_row, requant, tile| unsafe {
                x86::$module::tile::<true>(lanes, across, blocks, per_lane, per_row, requant, tile)
            },
            // SAFETY: as for the tile.
            max_kernel: |pairs, blocks, per_lane, per_row, requant, tile| unsafe {
                x86::$module::max_tile(pairs, blocks, per_lane, per_row, requant, tile)
            },
            // SAFETY: as for the tile.
            folded: Some(
                |lanes, across, blocks, per_lane, per_row, requant, tile| unsafe {
                    x86::$module::tile::<false>(
                        lanes, across, blocks, per_lane, per_row, requant, tile,
                    )
                },
            ),
            transpose: $transpose,
        }
    };
}

/// 8 x 8 tiles: SDOT and NEON at `dotprod`, ymm VNNI at `avx512vnni`
/// and (VEX-encoded, AVX2's narrowings) at `avxvnni`, AVX2's 16-bit
/// products at `avx2` and `avx512`, else [`portable_tile`].
#[cfg_attr(
    not(any(target_arch = "aarch64", target_arch = "x86_64")),
    allow(unused_variables)
)]
fn tiles_8(isa: Isa) -> Tiles<8> {
    #[cfg(target_arch = "aarch64")]
    if isa.dotprod() {
        return Tiles {
            // SAFETY: an `Isa` at dotprod exists only where the CPU has
            // the dot-product instructions (`Isa::new`).
            kernel: |lanes, across, blocks, per_lane, per_row, requant, tile| unsafe {
                neon::tile(lanes, across, blocks, per_lane, per_row, requant, tile)
            },
            // SAFETY: as for the tile.
            max_kernel: |pairs, blocks, per_lane, per_row, requant, tile| unsafe {
                neon::max_tile(pairs, blocks, per_lane, per_row, requant, tile)
            },
            folded: None,
            transpose: neon::transpose,
        };
    }
    #[cfg(target_arch = "x86_64")]
    if isa.avx512_vnni() {
        // The CPU has AVX-512 F, BW, VL and VNNI.
        return x86_tiles!(w8, transpose);
    }
    #[cfg(target_arch = "x86_64")]
    if isa.avx_vnni() {
        // The CPU has AVX2 and AVX-VNNI.
        return x86_tiles!(w8_vex, transpose);
    }
    #[cfg(target_arch = "x86_64")]
    if isa.widened_int8() {
        // The CPU has AVX2; the sums are exact, nothing folded out.
        return Tiles {
            folded: None,
            ..x86_tiles!(w8_avx2, transpose)
        };
    }
    Tiles {
        kernel: portable_tile,
        max_kernel: portable_max_tile,
        folded: None,
        transpose,
    }
}

/// 16 x 16 tiles: zmm VNNI at `avx512vnni`, else [`portable_tile`]; on
/// x86 the transposition in SSE2 at every level.
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
pub(crate) fn tiles_16(isa: Isa) -> Tiles<16> {
    #[cfg(target_arch = "x86_64")]
    {
        if isa.avx512_vnni() {
            return x86_tiles!(w16, x86::transpose_16);
        }
        Tiles {
            kernel: portable_tile,
            max_kernel: portable_max_tile,
            folded: None,
            transpose: x86::transpose_16,
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    Tiles {
        kernel: portable_tile,
        max_kernel: portable_max_tile,
        folded: None,
        transpose,
    }
}

/// The tile kernel value by value.
fn portable_tile<const R: usize>(
    lanes: &[u8],
    across: &[u8],
    blocks: usize,
    lane_offsets: &[i32; R],
    across_offsets: &[i32; R],
    requant: &Requant,
    tile: &mut [[u8; R]; R],
) {
    let sums = sums::<R>(lanes, across, blocks);
    for (j, row) in tile.iter_mut().enumerate() {
        for (i, v) in row.iter_mut().enumerate() {
            let sum = sums[j][i].wrapping_add(lane_offsets[i]);
            *v = requant.apply(sum.wrapping_add(across_offsets[j]));
        }
    }
}

/// The pooled tile kernel value by value.
fn portable_max_tile<const R: usize>(
    pairs: &mut dyn Iterator<Item = (&[u8], &[u8])>,
    blocks: usize,
    lane_offsets: &[i32; R],
    across_offsets: &[i32; R],
    requant: &Requant,
    tile: &mut [[u8; R]; R],
) {
    let mut most = [[i32::MIN; R]; R];
    for (lanes, across) in pairs {
        for (most, sums) in most.iter_mut().zip(sums::<R>(lanes, across, blocks)) {
            for (m, s) in most.iter_mut().zip(sums) {
                *m = (*m).max(s);
            }
        }
    }
    for (j, row) in tile.iter_mut().enumerate() {
        for (i, v) in row.iter_mut().enumerate() {
            let sum = most[j][i].wrapping_add(lane_offsets[i]);
            *v = requant.apply(sum.wrapping_add(across_offsets[j]));
        }
    }
}

/// `sums[j][i]`: the sum over k of column i of `lanes` times column j of
/// `across`, value by value.
fn sums<const R: usize>(lanes: &[u8], across: &[u8], blocks: usize) -> [[i32; R]; R] {
    let mut sums = [[0i32; R]; R];
    for (l, a) in lanes
        .chunks_exact(block(R))
        .zip(across.chunks_exact(block(R)))
        .take(blocks)
    {
        for (j, row) in sums.iter_mut().enumerate() {
            for (i, sum) in row.iter_mut().enumerate() {
                let dot: i32 = (0..4)
                    .map(|t| i32::from(l[4 * i + t] as i8) * i32::from(a[4 * j + t] as i8))
                    .sum();
                *sum = sum.wrapping_add(dot);
            }
        }
    }
    sums
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::Requant;
    use std::arch::aarch64::*;
    use std::arch::asm;

    /// The tiles' width.
    const R: usize = 8;
    const BLOCK: usize = super::block(R);

    /// The tile kernel ([`super::TileKernel`]) in SDOT and NEON.
    ///
    /// # Safety
    /// The CPU has the dot-product instructions.
    #[target_feature(enable = "dotprod")]
    pub(super) unsafe fn tile(
        lanes: &[u8],
        across: &[u8],
        blocks: usize,
        lane_offsets: &[i32; R],
        across_offsets: &[i32; R],
        requant: &Requant,
        out: &mut [[u8; R]; R],
    ) {
        let len = blocks * BLOCK;
        let (lanes, across) = (&lanes[..len], &across[..len]);
        // The sums start from the constants.
        let s = constants([vdupq_n_s32(0); 16], lane_offsets, across_offsets);
        // SAFETY: both slices hold `blocks` blocks; the CPU has SDOT (the
        // caller's guarantee).
        let s = unsafe { sums(s, lanes.as_ptr(), across.as_ptr(), blocks) };
        requantize(s, requant, out)
    }

    /// The pooled tile kernel ([`super::MaxTileKernel`]) in SDOT and NEON.
    ///
    /// # Safety
    /// The CPU has the dot-product instructions.
    #[target_feature(enable = "dotprod")]
    pub(super) unsafe fn max_tile(
        pairs: &mut dyn Iterator<Item = (&[u8], &[u8])>,
        blocks: usize,
        lane_offsets: &[i32; R],
        across_offsets: &[i32; R],
        requant: &Requant,
        out: &mut [[u8; R]; R],
    ) {
        let len = blocks * BLOCK;
        let mut most = [vdupq_n_s32(i32::MIN); 16];
        for (lanes, across) in pairs {
            let (lanes, across) = (&lanes[..len], &across[..len]);
            // SAFETY: as in `tile`.
            let s = unsafe {
                sums(
                    [vdupq_n_s32(0); 16],
                    lanes.as_ptr(),
                    across.as_ptr(),
                    blocks,
                )
            };
            for (m, s) in most.iter_mut().zip(s) {
                *m = vmaxq_s32(*m, s);
            }
        }
        requantize(constants(most, lane_offsets, across_offsets), requant, out)
    }

    /// `s` (row j's lanes 0 to 3 in `s[2j]`, 4 to 7 in `s[2j + 1]`) plus
    /// the lanes' and the rows' constants.
    #[inline]
    #[target_feature(enable = "dotprod")]
    fn constants(
        mut s: [int32x4_t; 16],
        lane_offsets: &[i32; R],
        across_offsets: &[i32; R],
    ) -> [int32x4_t; 16] {
        // SAFETY: `lane_offsets` holds eight i32: two loads of four.
        let (first, second) = unsafe {
            (
                vld1q_s32(lane_offsets.as_ptr()),
                vld1q_s32(lane_offsets[4..].as_ptr()),
            )
        };
        for (j, pair) in s.chunks_exact_mut(2).enumerate() {
            let across = vdupq_n_s32(across_offsets[j]);
            pair[0] = vaddq_s32(pair[0], vaddq_s32(first, across));
            pair[1] = vaddq_s32(pair[1], vaddq_s32(second, across));
        }
        s
    }

    /// The sums `s` (as in [`constants`]) requantized into `out`.
    #[inline]
    #[target_feature(enable = "dotprod")]
    fn requantize(s: [int32x4_t; 16], requant: &Requant, out: &mut [[u8; R]; R]) {
        let mult = vdupq_n_s32(requant.mult);
        // sqdmulh is floor(2·v·mult / 2³²), and the rounding shift right
        // by the rest, floor(x / 2^rest + 1/2), of that floor is that of
        // 2·v·mult / 2^shift: tract's single rounding.
        let rest = vdupq_n_s32(32 - requant.shift as i32);
        let zero_point = vdupq_n_s16(requant.zero_point as i16);
        let (high, low) = (
            vdupq_n_u8(requant.high as u8),
            vdupq_n_u8(requant.low as u8),
        );
        let row = |j: usize| {
            let scale = |v: int32x4_t| vrshlq_s32(vqdmulhq_s32(v, mult), rest);
            let (v0, v1) = (scale(s[2 * j]), scale(s[2 * j + 1]));
            vqaddq_s16(vqmovn_high_s32(vqmovn_s32(v0), v1), zero_point)
        };
        let flip = vdupq_n_u8(requant.flip);
        for (pair, bytes) in out.as_flattened_mut().chunks_exact_mut(2 * R).enumerate() {
            let both = vqmovun_high_s16(vqmovun_s16(row(2 * pair)), row(2 * pair + 1));
            let both = veorq_u8(vmaxq_u8(vminq_u8(both, high), low), flip);
            // SAFETY: `bytes` is 16 bytes, two output rows.
            unsafe { vst1q_u8(bytes.as_mut_ptr(), both) };
        }
    }

    /// `rows` transposed into `out`: `out[i][d] = rows[d][i]`, by three
    /// levels of `trn1`/`trn2` (bytes, pairs, quadruples).
    pub(super) fn transpose(rows: [&[u8; R]; R], out: &mut [[u8; R]; R]) {
        // SAFETY: NEON is part of every aarch64 target; each row and each
        // output row is 8 bytes.
        unsafe {
            let r = rows.map(|row| vld1_u8(row.as_ptr()));
            let bytes = [
                vtrn_u8(r[0], r[1]),
                vtrn_u8(r[2], r[3]),
                vtrn_u8(r[4], r[5]),
                vtrn_u8(r[6], r[7]),
            ];
            let pairs = |x, y| vtrn_u16(vreinterpret_u16_u8(x), vreinterpret_u16_u8(y));
            // Columns 0 and 4, 2 and 6 (even), 1 and 5, 3 and 7 (odd) of
            // rows 0 to 3 and of rows 4 to 7.
            let (even_top, odd_top) =
                (pairs(bytes[0].0, bytes[1].0), pairs(bytes[0].1, bytes[1].1));
            let (even_bottom, odd_bottom) =
                (pairs(bytes[2].0, bytes[3].0), pairs(bytes[2].1, bytes[3].1));
            let quads = |x, y| vtrn_u32(vreinterpret_u32_u16(x), vreinterpret_u32_u16(y));
            let c04 = quads(even_top.0, even_bottom.0);
            let c15 = quads(odd_top.0, odd_bottom.0);
            let c26 = quads(even_top.1, even_bottom.1);
            let c37 = quads(odd_top.1, odd_bottom.1);
            let columns = [c04.0, c15.0, c26.0, c37.0, c04.1, c15.1, c26.1, c37.1];
            for (column, row) in columns.iter().zip(out.iter_mut()) {
                vst1_u8(row.as_mut_ptr(), vreinterpret_u8_u32(*column));
            }
        }
    }

    /// The sixteen SDOTs of one block: lanes 0 to 3 and 4 to 7 in
    /// `$l0`, `$l1`, the rows' columns 0 to 3 and 4 to 7 in `$a0`, `$a1`;
    /// row j's sums in v(16 + 2j) and v(17 + 2j).
    macro_rules! block {
        ($l0:literal, $l1:literal, $a0:literal, $a1:literal) => {
            concat!(
                "sdot v16.4s, ",
                $l0,
                ".16b, ",
                $a0,
                ".4b[0]\n",
                "sdot v17.4s, ",
                $l1,
                ".16b, ",
                $a0,
                ".4b[0]\n",
                "sdot v18.4s, ",
                $l0,
                ".16b, ",
                $a0,
                ".4b[1]\n",
                "sdot v19.4s, ",
                $l1,
                ".16b, ",
                $a0,
                ".4b[1]\n",
                "sdot v20.4s, ",
                $l0,
                ".16b, ",
                $a0,
                ".4b[2]\n",
                "sdot v21.4s, ",
                $l1,
                ".16b, ",
                $a0,
                ".4b[2]\n",
                "sdot v22.4s, ",
                $l0,
                ".16b, ",
                $a0,
                ".4b[3]\n",
                "sdot v23.4s, ",
                $l1,
                ".16b, ",
                $a0,
                ".4b[3]\n",
                "sdot v24.4s, ",
                $l0,
                ".16b, ",
                $a1,
                ".4b[0]\n",
                "sdot v25.4s, ",
                $l1,
                ".16b, ",
                $a1,
                ".4b[0]\n",
                "sdot v26.4s, ",
                $l0,
                ".16b, ",
                $a1,
                ".4b[1]\n",
                "sdot v27.4s, ",
                $l1,
                ".16b, ",
                $a1,
                ".4b[1]\n",
                "sdot v28.4s, ",
                $l0,
                ".16b, ",
                $a1,
                ".4b[2]\n",
                "sdot v29.4s, ",
                $l1,
                ".16b, ",
                $a1,
                ".4b[2]\n",
                "sdot v30.4s, ",
                $l0,
                ".16b, ",
                $a1,
                ".4b[3]\n",
                "sdot v31.4s, ",
                $l1,
                ".16b, ",
                $a1,
                ".4b[3]\n",
            )
        };
    }

    /// `s` plus the tile's sums (`s[2j]` lanes 0 to 3 and `s[2j + 1]`
    /// lanes 4 to 7 of row j): tract's SDOT loop, two blocks per turn.
    ///
    /// # Safety
    /// The CPU has the dot-product instructions; `lanes` and `across`
    /// point to `blocks` blocks.
    #[inline(always)]
    unsafe fn sums(
        mut s: [int32x4_t; 16],
        lanes: *const u8,
        across: *const u8,
        blocks: usize,
    ) -> [int32x4_t; 16] {
        // SAFETY: the loads read `blocks` blocks from each pointer, which
        // the caller guarantees; SDOT is there (the caller's guarantee
        // too); the registers written are declared.
        unsafe {
            asm!(
            "cbz {pairs}, 3f",
            "2:",
            "ld1 {{v0.16b, v1.16b, v2.16b, v3.16b}}, [{l}], #64",
            "ld1 {{v4.16b, v5.16b, v6.16b, v7.16b}}, [{a}], #64",
            block!("v0", "v1", "v4", "v5"),
            block!("v2", "v3", "v6", "v7"),
            "subs {pairs}, {pairs}, #1",
            "b.ne 2b",
            "3:",
            "cbz {odd}, 4f",
            "ld1 {{v0.16b, v1.16b}}, [{l}]",
            "ld1 {{v4.16b, v5.16b}}, [{a}]",
            block!("v0", "v1", "v4", "v5"),
            "4:",
            l = inout(reg) lanes => _,
            a = inout(reg) across => _,
            pairs = inout(reg) blocks / 2 => _,
            odd = in(reg) blocks % 2,
            inout("v16") s[0], inout("v17") s[1], inout("v18") s[2], inout("v19") s[3],
            inout("v20") s[4], inout("v21") s[5], inout("v22") s[6], inout("v23") s[7],
            inout("v24") s[8], inout("v25") s[9], inout("v26") s[10], inout("v27") s[11],
            inout("v28") s[12], inout("v29") s[13], inout("v30") s[14], inout("v31") s[15],
            out("v0") _, out("v1") _, out("v2") _, out("v3") _,
            out("v4") _, out("v5") _, out("v6") _, out("v7") _,
            options(nostack, readonly),
            );
        }
        s
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::Requant;

    /// How the tiles make bytes of the scaled sums (each
    /// `(v·mult + 2^(shift − 2)) >> (shift − 1)` plus the zero point,
    /// in 32 bits): where the upper clamp is 255, the lower clamp and then
    /// a saturating narrowing, unsigned (`Unsigned`) or, with 128 less in
    /// the zero point and the lower clamp, signed into int8 (`Signed`,
    /// where the bytes' sign bits are flipped: `v − 128` is `v ^ 0x80`
    /// for v in 0..=255); else both clamps, the flip, the low byte
    /// (`Clamped`).
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub(super) enum Narrowing {
        Unsigned,
        Signed,
        Clamped,
    }

    impl Narrowing {
        pub(super) fn of(requant: &Requant) -> Narrowing {
            match (requant.high, requant.flip) {
                (255, 0) => Narrowing::Unsigned,
                (255, 0x80) => Narrowing::Signed,
                _ => Narrowing::Clamped,
            }
        }

        /// 128 where the bytes are made signed, else 0.
        fn offset(self) -> i32 {
            if self == Narrowing::Signed {
                128
            } else {
                0
            }
        }

        /// The rounding constant with the zero point in it,
        /// `2^(shift − 2) + zero point · 2^(shift − 1)`: the shift's
        /// floor is the floor plus the zero point, and no sum leaves i64
        /// (`|v·mult| < 2^62`, and the rest under 2^62 for shifts to
        /// [`super::MAX_SHIFT`]).
        pub(super) fn rounding(self, requant: &Requant) -> i64 {
            let zero_point = i64::from(requant.zero_point - self.offset());
            (1i64 << (requant.shift - 2)) + (zero_point << (requant.shift - 1))
        }

        /// The lower clamp of the scaled sums.
        pub(super) fn low(self, requant: &Requant) -> i32 {
            requant.low - self.offset()
        }
    }

    /// The intrinsics of zmm registers by the names the tiles use.
    mod zmm {
        use std::arch::x86_64::*;
        pub(super) use std::arch::x86_64::{
            __m512i as Vector, _mm512_add_epi32 as add_epi32, _mm512_add_epi64 as add_epi64,
            _mm512_dpbusd_epi32 as dpbusd, _mm512_loadu_si512 as loadu,
            _mm512_max_epi32 as max_epi32, _mm512_min_epi32 as min_epi32,
            _mm512_mul_epi32 as mul_epi32, _mm512_set1_epi32 as set1_epi32,
            _mm512_set1_epi64 as set1_epi64, _mm512_set1_epi8 as set1_epi8,
            _mm512_setzero_si512 as setzero, _mm512_sra_epi32 as sra_epi32,
            _mm512_srli_epi64 as srli_epi64, _mm512_storeu_si512 as storeu,
            _mm512_sub_epi32 as sub_epi32, _mm512_xor_si512 as xor,
        };

        /// The odd 32-bit lanes of `odd`, the even ones of `even`.
        #[target_feature(enable = "avx512f")]
        pub(super) fn blend_odd(even: Vector, odd: Vector) -> Vector {
            _mm512_mask_blend_epi32(0xAAAA, even, odd)
        }

        /// The low byte of each of the 16 lanes of `v`, into `row`.
        #[target_feature(enable = "avx512f")]
        pub(super) fn store_bytes(row: &mut [u8; 16], v: Vector) {
            // SAFETY: `row` is the 16 bytes stored.
            unsafe { _mm_storeu_si128(row.as_mut_ptr().cast(), _mm512_cvtepi32_epi8(v)) }
        }

        /// Each of the 16 lanes of `v`, non-negative, at most 255, into
        /// `row`.
        #[target_feature(enable = "avx512f")]
        pub(super) fn store_unsigned(row: &mut [u8; 16], v: Vector) {
            // SAFETY: `row` is the 16 bytes stored.
            unsafe { _mm_storeu_si128(row.as_mut_ptr().cast(), _mm512_cvtusepi32_epi8(v)) }
        }

        /// Each of the 16 lanes of `v`, at least −128, at most 127, into
        /// `row` as int8.
        #[target_feature(enable = "avx512f")]
        pub(super) fn store_signed(row: &mut [u8; 16], v: Vector) {
            // SAFETY: `row` is the 16 bytes stored.
            unsafe { _mm_storeu_si128(row.as_mut_ptr().cast(), _mm512_cvtsepi32_epi8(v)) }
        }
    }

    /// The AVX2 intrinsics of ymm registers by the names the tiles use.
    mod ymm {
        use std::arch::x86_64::*;
        pub(super) use std::arch::x86_64::{
            __m256i as Vector, _mm256_add_epi32 as add_epi32, _mm256_add_epi64 as add_epi64,
            _mm256_loadu_si256 as loadu, _mm256_max_epi32 as max_epi32,
            _mm256_min_epi32 as min_epi32, _mm256_mul_epi32 as mul_epi32,
            _mm256_set1_epi32 as set1_epi32, _mm256_set1_epi64x as set1_epi64,
            _mm256_set1_epi8 as set1_epi8, _mm256_setzero_si256 as setzero,
            _mm256_sra_epi32 as sra_epi32, _mm256_srli_epi64 as srli_epi64,
            _mm256_storeu_si256 as storeu, _mm256_sub_epi32 as sub_epi32, _mm256_xor_si256 as xor,
        };

        /// The odd 32-bit lanes of `odd`, the even ones of `even`.
        #[target_feature(enable = "avx2")]
        pub(super) fn blend_odd(even: Vector, odd: Vector) -> Vector {
            _mm256_blend_epi32::<0xAA>(even, odd)
        }
    }

    /// ymm registers with AVX-512 VL: `vpdpbusd` and the narrowings.
    mod ymm_avx512 {
        pub(super) use super::ymm::*;
        pub(super) use std::arch::x86_64::_mm256_dpbusd_epi32 as dpbusd;
        use std::arch::x86_64::*;

        /// The low byte of each of the 8 lanes of `v`, into `row`.
        #[target_feature(enable = "avx512f,avx512vl")]
        pub(super) fn store_bytes(row: &mut [u8; 8], v: Vector) {
            // SAFETY: `row` is the 8 bytes stored.
            unsafe { _mm_storel_epi64(row.as_mut_ptr().cast(), _mm256_cvtepi32_epi8(v)) }
        }

        /// Each of the 8 lanes of `v`, non-negative, at most 255, into
        /// `row`.
        #[target_feature(enable = "avx512f,avx512vl")]
        pub(super) fn store_unsigned(row: &mut [u8; 8], v: Vector) {
            // SAFETY: `row` is the 8 bytes stored.
            unsafe { _mm_storel_epi64(row.as_mut_ptr().cast(), _mm256_cvtusepi32_epi8(v)) }
        }

        /// Each of the 8 lanes of `v`, at least −128, at most 127, into
        /// `row` as int8.
        #[target_feature(enable = "avx512f,avx512vl")]
        pub(super) fn store_signed(row: &mut [u8; 8], v: Vector) {
            // SAFETY: `row` is the 8 bytes stored.
            unsafe { _mm_storel_epi64(row.as_mut_ptr().cast(), _mm256_cvtsepi32_epi8(v)) }
        }
    }

    /// ymm registers with AVX2 alone: the narrowings as AVX2's saturating
    /// packs, to 16 bits and then to bytes (each 128-bit half of the
    /// register packs its own four lanes).
    mod ymm_packs {
        pub(super) use super::ymm::*;
        use std::arch::x86_64::*;

        /// The four bytes at the start of each 128-bit half of `bytes`,
        /// into `row`.
        #[target_feature(enable = "avx2")]
        fn store_halves(row: &mut [u8; 8], bytes: Vector) {
            let (low, high) = (
                _mm256_castsi256_si128(bytes),
                _mm256_extracti128_si256::<1>(bytes),
            );
            // SAFETY: `row` is the 8 bytes stored.
            unsafe { _mm_storel_epi64(row.as_mut_ptr().cast(), _mm_unpacklo_epi32(low, high)) }
        }

        /// Each of the 8 lanes of `v`, 0 to 255, into `row` (the lanes
        /// are their low bytes).
        #[target_feature(enable = "avx2")]
        pub(super) fn store_bytes(row: &mut [u8; 8], v: Vector) {
            store_unsigned(row, v)
        }

        /// Each of the 8 lanes of `v`, non-negative, at most 255, into
        /// `row`.
        #[target_feature(enable = "avx2")]
        pub(super) fn store_unsigned(row: &mut [u8; 8], v: Vector) {
            let words = _mm256_packs_epi32(v, v);
            store_halves(row, _mm256_packus_epi16(words, words))
        }

        /// Each of the 8 lanes of `v`, at least −128, at most 127, into
        /// `row` as int8.
        #[target_feature(enable = "avx2")]
        pub(super) fn store_signed(row: &mut [u8; 8], v: Vector) {
            let words = _mm256_packs_epi32(v, v);
            store_halves(row, _mm256_packs_epi16(words, words))
        }
    }

    /// ymm registers with AVX-VNNI alone (no AVX-512: Intel's Gracemont
    /// cores, the N100): `vpdpbusd` in its VEX form, AVX2's narrowings.
    mod ymm_avxvnni {
        pub(super) use super::ymm_packs::*;
        pub(super) use std::arch::x86_64::_mm256_dpbusd_avx_epi32 as dpbusd;
    }

    /// The sums of a tile's blocks of `$lanes` and `$across`, as the
    /// first token says:
    /// `vnni`, per block the lanes' bytes, their sign bits flipped (each
    /// `l + 128`, unsigned), one `vpdpbusd` per row against its column's
    /// four bytes broadcast, and one of ones against the rows' block for
    /// each column's sum, so that 128 times the sums can be taken back
    /// out with the constants; `widened` (AVX2 alone, 8 columns), per
    /// block the lanes' and the rows' bytes sign-extended to 16 bits, the
    /// even ones (bytes 0 and 2 of each column's four) and the odd ones
    /// apart, and per row its column's two pairs of words broadcast
    /// and multiplied by the lanes' and added in pairs
    /// (`vpmaddwd`): the exact sums, where `vpmaddubsw`'s pairs would
    /// saturate, and no column sums. The rows' words are made a chunk of
    /// blocks at a time into memory, from which each is broadcast by a
    /// load (from registers the compiler broadcasts them by shuffles,
    /// which take the ports the products need).
    macro_rules! block_sums {
        (vnni, $lanes:expr, $across:expr) => {{
            let (lanes, across): (&[u8], &[u8]) = ($lanes, $across);
            let (flip, ones) = (set1_epi8(-128), set1_epi8(1));
            let mut sums: [Vector; R] = [setzero(); R];
            let mut column_sums = setzero();
            for (l, a) in lanes
                .chunks_exact(block(R))
                .zip(across.chunks_exact(block(R)))
            {
                // SAFETY: each chunk is one register's bytes.
                let (l, rows) = unsafe { (loadu(l.as_ptr().cast()), loadu(a.as_ptr().cast())) };
                let l = xor(l, flip);
                if SUMS {
                    column_sums = dpbusd(column_sums, ones, rows);
                }
                for (sum, column) in sums.iter_mut().zip(a.chunks_exact(4)) {
                    let column = i32::from_le_bytes([column[0], column[1], column[2], column[3]]);
                    *sum = dpbusd(*sum, l, set1_epi32(column));
                }
            }
            let mut column_totals = [0i32; R];
            // SAFETY: R i32 are one register's bytes.
            unsafe { storeu(column_totals.as_mut_ptr().cast(), column_sums) };
            (sums, column_totals)
        }};
        (widened, $lanes:expr, $across:expr) => {{
            use std::arch::x86_64::{
                _mm256_madd_epi16 as madd, _mm256_slli_epi16 as slli_epi16,
                _mm256_srai_epi16 as srai_epi16,
            };
            /// Blocks whose rows' words are made at once.
            const CHUNK: usize = 32;
            let (lanes, across): (&[u8], &[u8]) = ($lanes, $across);
            let even = |v: Vector| srai_epi16::<8>(slli_epi16::<8>(v));
            let odd = |v: Vector| srai_epi16::<8>(v);
            let mut sums: [Vector; R] = [setzero(); R];
            // Per block, the even words' pairs of the R columns, then the
            // odd ones'.
            let mut words = [[0i32; 2 * R]; CHUNK];
            for (lanes, across) in lanes
                .chunks(CHUNK * block(R))
                .zip(across.chunks(CHUNK * block(R)))
            {
                for (w, a) in words.iter_mut().zip(across.chunks_exact(block(R))) {
                    // SAFETY: `a` is one register's bytes, `w` two.
                    unsafe {
                        let rows = loadu(a.as_ptr().cast());
                        storeu(w.as_mut_ptr().cast(), even(rows));
                        storeu(w.as_mut_ptr().add(R).cast(), odd(rows));
                    }
                }
                for (w, l) in words.iter().zip(lanes.chunks_exact(block(R))) {
                    // SAFETY: `l` is one register's bytes.
                    let l = unsafe { loadu(l.as_ptr().cast()) };
                    let (l_even, l_odd) = (even(l), odd(l));
                    for (j, sum) in sums.iter_mut().enumerate() {
                        let products = add_epi32(
                            madd(l_even, set1_epi32(w[j])),
                            madd(l_odd, set1_epi32(w[R + j])),
                        );
                        *sum = add_epi32(*sum, products);
                    }
                }
            }
            (sums, [0; R])
        }};
    }

    /// Defines, in a module of its own, the tile kernels
    /// ([`super::TileKernel`], [`super::MaxTileKernel`]) for panels of
    /// `$r` columns in the registers of module `$w`, compiled for the
    /// CPU features `$features`, the sums of each block as `$sums` says
    /// ([`block_sums`]). Then tract's
    /// requantization, `(2·v·mult + 2^(shift − 1)) >> shift`, as
    /// `(v·mult + 2^(shift − 2)) >> (shift − 1)` (the same floor) in
    /// 64-bit lanes, even and odd ones apart, the zero point in the
    /// rounding constant; as `shift − 1` is at least 32, each result is
    /// its sum's high half shifted by `shift − 33`, so the even lanes'
    /// high halves move down to their own places, the odd lanes' are
    /// blended in, and one 32-bit arithmetic shift makes all; the
    /// clamps and the bytes as [`super::Narrowing`] says.
    macro_rules! tiles {
        ($module:ident, $r:literal, $w:ident, $features:literal, $sums:ident) => {
            pub(super) mod $module {
                use super::super::{block, Requant};
                use super::$w::*;
                use std::arch::x86_64::_mm_cvtsi32_si128;

                const R: usize = $r;

                /// The tile's sums (row j's in `sums[j]`) and the rows'
                /// column sums where the lanes' sums need them taken out
                /// (`vnni` where `SUMS`; else zeros): [`block_sums`].
                #[inline]
                #[target_feature(enable = $features)]
                fn dot<const SUMS: bool>(
                    lanes: &[u8],
                    across: &[u8],
                    blocks: usize,
                ) -> ([Vector; R], [i32; R]) {
                    let len = blocks * block(R);
                    block_sums!($sums, &lanes[..len], &across[..len])
                }

                /// Row j of `out`: `v[j]` plus the lanes' constants and
                /// `constants[j]`, requantized ([`super::Narrowing`]).
                #[inline]
                #[target_feature(enable = $features)]
                pub(in super::super) fn requantize(
                    v: &[Vector; R],
                    constants: &[i32; R],
                    lane_offsets: &[i32; R],
                    requant: &Requant,
                    out: &mut [[u8; R]; R],
                ) {
                    use super::Narrowing;
                    // SAFETY: R i32 are one register's bytes.
                    let lane_offsets = unsafe { loadu(lane_offsets.as_ptr().cast()) };
                    let narrowing = Narrowing::of(requant);
                    let mult = set1_epi64(i64::from(requant.mult));
                    let round = set1_epi64(narrowing.rounding(requant));
                    let shift = _mm_cvtsi32_si128(requant.shift as i32 - 33);
                    let low = set1_epi32(narrowing.low(requant));
                    let scaled = |v: &Vector, constant: &i32| {
                        let v = add_epi32(add_epi32(*v, lane_offsets), set1_epi32(*constant));
                        let even = add_epi64(mul_epi32(v, mult), round);
                        let odd = add_epi64(mul_epi32(srli_epi64::<32>(v), mult), round);
                        sra_epi32(blend_odd(srli_epi64::<32>(even), odd), shift)
                    };
                    let rows = out.iter_mut().zip(v).zip(constants);
                    match narrowing {
                        Narrowing::Unsigned => {
                            for ((row, v), constant) in rows {
                                store_unsigned(row, max_epi32(scaled(v, constant), low));
                            }
                        }
                        Narrowing::Signed => {
                            for ((row, v), constant) in rows {
                                store_signed(row, max_epi32(scaled(v, constant), low));
                            }
                        }
                        Narrowing::Clamped => {
                            let high = set1_epi32(requant.high);
                            let flip = set1_epi32(i32::from(requant.flip));
                            for ((row, v), constant) in rows {
                                let clamped = max_epi32(min_epi32(scaled(v, constant), high), low);
                                store_bytes(row, xor(clamped, flip));
                            }
                        }
                    }
                }

                /// The tile kernel for panels of this many columns; where
                /// not `SUMS`, 128 times the rows' column sums are already
                /// out of `across_offsets` (constant rows:
                /// [`super::super::ProductK4`]'s folded offsets). The CPU
                /// must have the module's features.
                #[target_feature(enable = $features)]
                pub(in super::super) fn tile<const SUMS: bool>(
                    lanes: &[u8],
                    across: &[u8],
                    blocks: usize,
                    lane_offsets: &[i32; R],
                    across_offsets: &[i32; R],
                    requant: &Requant,
                    out: &mut [[u8; R]; R],
                ) {
                    let (sums, column_totals) = dot::<SUMS>(lanes, across, blocks);
                    let constants: [i32; R] = std::array::from_fn(|j| {
                        across_offsets[j].wrapping_sub(column_totals[j].wrapping_mul(128))
                    });
                    requantize(&sums, &constants, lane_offsets, requant, out)
                }

                /// The pooled tile kernel for panels of this many
                /// columns: each batch's sums, 128 times the column sums
                /// taken out, their maximum, requantized once; the CPU
                /// must have the module's features.
                #[target_feature(enable = $features)]
                pub(in super::super) fn max_tile(
                    pairs: &mut dyn Iterator<Item = (&[u8], &[u8])>,
                    blocks: usize,
                    lane_offsets: &[i32; R],
                    across_offsets: &[i32; R],
                    requant: &Requant,
                    out: &mut [[u8; R]; R],
                ) {
                    let mut most = [set1_epi32(i32::MIN); R];
                    for (lanes, across) in pairs {
                        let (sums, column_totals) = dot::<true>(lanes, across, blocks);
                        for ((m, sum), total) in most.iter_mut().zip(sums).zip(column_totals) {
                            let exact = sub_epi32(sum, set1_epi32(total.wrapping_mul(128)));
                            *m = max_epi32(*m, exact);
                        }
                    }
                    requantize(&most, across_offsets, lane_offsets, requant, out)
                }
            }
        };
    }

    tiles!(
        w16,
        16,
        zmm,
        "avx2,avx512f,avx512bw,avx512vl,avx512vnni",
        vnni
    );
    tiles!(
        w8,
        8,
        ymm_avx512,
        "avx2,avx512f,avx512bw,avx512vl,avx512vnni",
        vnni
    );
    tiles!(w8_vex, 8, ymm_avxvnni, "avx2,avxvnni", vnni);
    tiles!(w8_avx2, 8, ymm_packs, "avx2", widened);

    /// [`crate::ConvK4`]'s tile of 16 positions by 16 output channels:
    /// per group of four input channels and tap, the positions' 16 words
    /// of the planes at the tap's offset from `first` (one load, the
    /// lanes outside the image's columns for the tap's column the pad
    /// value instead: `masks[column]`), their sign bits flipped, one
    /// `vpdpbusd` per output channel against its four weights broadcast
    /// from `across` (the blocks in the same order); the weights' column
    /// sums are in `across_offsets` already. The CPU must have AVX-512 F,
    /// BW, VL and VNNI.
    #[target_feature(enable = "avx2,avx512f,avx512bw,avx512vl,avx512vnni")]
    pub(in super::super) fn conv_tile(
        planes: &[u8],
        reads: &crate::implicit::ConvReads,
        across: &[u8],
        lane_offsets: &[i32; 16],
        across_offsets: &[i32; 16],
        requant: &super::Requant,
        out: &mut [[u8; 16]; 16],
    ) {
        use std::arch::x86_64::_mm512_mask_loadu_epi32;
        use zmm::*;
        let taps = reads.taps;
        let blocks = reads.groups * taps.len();
        assert!(
            reads.end() <= planes.len() && across.len() >= 64 * blocks,
            "ConvK4: tile reads to {} of {} bytes, {blocks} blocks of {} bytes of weights",
            reads.end(),
            planes.len(),
            across.len()
        );
        let (flip, pad) = (set1_epi8(-128), set1_epi8(reads.pad as i8));
        let mut sums: [Vector; 16] = [setzero(); 16];
        let per_group = 64 * taps.len();
        for (group, weights) in across[..64 * blocks].chunks_exact(per_group).enumerate() {
            let base = reads.first + group * reads.group_bytes;
            for (&(offset, column), a) in taps.iter().zip(weights.chunks_exact(64)) {
                // SAFETY: 64 bytes from base + offset lie within `planes`
                // (asserted: `end` is past the last group's last tap's).
                let l = unsafe {
                    _mm512_mask_loadu_epi32(
                        pad,
                        reads.masks[column],
                        planes.as_ptr().add(base + offset).cast(),
                    )
                };
                let l = xor(l, flip);
                for (sum, column) in sums.iter_mut().zip(a.chunks_exact(4)) {
                    let column = i32::from_le_bytes([column[0], column[1], column[2], column[3]]);
                    *sum = dpbusd(*sum, l, set1_epi32(column));
                }
            }
        }
        w16::requantize(&sums, across_offsets, lane_offsets, requant, out)
    }

    /// `rows` transposed, `out[i][d] = rows[d][i]`, 16 x 16 bytes: four
    /// rounds of SSE2 unpacks of row pairs (bytes, pairs, quadruples,
    /// halves), each putting pair p's low half at p and its high half at
    /// p + 8, which leaves column c in register c's bits reversed.
    pub(super) fn transpose_16(rows: [&[u8; 16]; 16], out: &mut [[u8; 16]; 16]) {
        use std::arch::x86_64::*;
        // SAFETY: each row is the 16 bytes loaded.
        let mut x = rows.map(|row| unsafe { _mm_loadu_si128(row.as_ptr().cast()) });
        for round in 0..4 {
            x = std::array::from_fn(|p| {
                let (a, b) = (x[2 * (p % 8)], x[2 * (p % 8) + 1]);
                // SAFETY: SSE2 is part of every x86-64 target.
                unsafe {
                    match (round, p < 8) {
                        (0, true) => _mm_unpacklo_epi8(a, b),
                        (0, false) => _mm_unpackhi_epi8(a, b),
                        (1, true) => _mm_unpacklo_epi16(a, b),
                        (1, false) => _mm_unpackhi_epi16(a, b),
                        (2, true) => _mm_unpacklo_epi32(a, b),
                        (2, false) => _mm_unpackhi_epi32(a, b),
                        (_, true) => _mm_unpacklo_epi64(a, b),
                        (_, false) => _mm_unpackhi_epi64(a, b),
                    }
                }
            });
        }
        for (c, row) in out.iter_mut().enumerate() {
            let register = x[(c as u8).reverse_bits() as usize >> 4];
            // SAFETY: `row` is the 16 bytes stored.
            unsafe { _mm_storeu_si128(row.as_mut_ptr().cast(), register) };
        }
    }
}

impl Op for ProductK4 {
    fn name(&self) -> StaticName {
        "ProductK4".into()
    }

    op_as_typed_op!();
}

impl EvalOp for ProductK4 {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(tvec!(self.run(&inputs)?.into_tvalue()))
    }
}

impl TypedOp for ProductK4 {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let output = self.output_type().fact(&*self.output_shape());
        match &self.packed {
            Some(pack) => pack.output_facts(&[&output]),
            None => Ok(tvec!(output)),
        }
    }

    as_op!();
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::substitute;
    use crate::MaxOverLastAxis;
    use tract_linalg::mmm::PackedExoticFact;
    use tract_onnx::tract_core::ops::cast::cast;
    use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat, PaddingSpec, PoolSpec};
    use tract_onnx::tract_core::ops::einsum::EinSum;
    use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
    use tract_onnx::tract_core::ops::nn::DataFormat;
    use tract_onnx::tract_core::ops::quant::{quantize_linear_u8, OffsetU8asI8};

    /// The panels' width of the tests that build panels by hand.
    const R: usize = 8;

    /// A deterministic spread of bytes.
    pub(crate) fn bytes(len: usize, seed: u32) -> Vec<u8> {
        let mut x = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        (0..len)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                (x >> 24) as u8
            })
            .collect()
    }

    /// Hand-derived: mult 2³⁰ with the whole shift 33 scales by 1/4, ties
    /// up (1.5 → 2, −1.5 → −1), then the zero point 10 and the clamps to
    /// 3..=200.
    #[test]
    fn requantizes_by_hand() {
        let requant = Requant {
            mult: 1 << 30,
            shift: 33,
            zero_point: 10,
            high: 200,
            low: 3,
            flip: 0,
        };
        let cases = [
            (6, 12),
            (-6, 9),
            (5, 11),
            (7, 12),
            (-7, 8),
            (-29, 3),
            (-30, 3),
            (0, 10),
            (2000, 200),
            (758, 200),
            (756, 199),
            (i32::MAX, 200),
            (i32::MIN, 3),
        ];
        for (v, want) in cases {
            assert_eq!(requant.apply(v), want, "{v}");
        }
    }

    /// The panel of `r` columns from `column` of a `k x mn` matrix of i8
    /// (row-major) in `PackedI8K4` form, `blocks` blocks (zeros past k and
    /// mn).
    fn panel_of(matrix: &[i8], k: usize, column: usize, blocks: usize, r: usize) -> Vec<u8> {
        let mn = matrix.len() / k;
        let mut panel = vec![0u8; blocks * block(r)];
        for c in 0..r.min(mn.saturating_sub(column)) {
            for row in 0..k {
                panel[(row / 4) * block(r) + c * 4 + row % 4] = matrix[row * mn + column + c] as u8;
            }
        }
        panel
    }

    /// The `portable` kernel and `pick`'s at every level of this CPU with
    /// tiles `r` wide, by name.
    fn every_kernel<K>(r: usize, portable: K, pick: impl Fn(Isa) -> K) -> Vec<(String, K)> {
        let mut kernels = vec![("portable".to_string(), portable)];
        for isa in Isa::supported() {
            if has_tiles(isa, r) {
                kernels.push((format!("{isa}"), pick(isa)));
            }
        }
        kernels
    }

    /// Every tile kernel of this CPU, 8 and 16 wide, against sums of the
    /// unpacked matrices and the requantization above.
    #[test]
    fn tiles_match_the_sums() {
        tiles_of_width_match_the_sums(tiles_8);
        tiles_of_width_match_the_sums(tiles_16);
    }

    /// The portable tile and those `tiles` gives at every level of this
    /// CPU, `R` wide: depths of 1 to 6 blocks (odd and even, k not a
    /// multiple of 4), values at the int8 extremes, constants on both
    /// axes, scales that saturate both ways.
    fn tiles_of_width_match_the_sums<const R: usize>(tiles: fn(Isa) -> Tiles<R>) {
        let portable: TileKernel<R> = portable_tile::<R>;
        let kernels = every_kernel(R, portable, |isa| tiles(isa).kernel);
        for (case, k) in [1usize, 4, 7, 8, 13, 21, 24].into_iter().enumerate() {
            let blocks = k.div_ceil(4);
            let seed = case as u32;
            let lanes: Vec<i8> = bytes(k * R, seed).into_iter().map(|b| b as i8).collect();
            let mut across: Vec<i8> = bytes(k * R, seed + 100)
                .into_iter()
                .map(|b| b as i8)
                .collect();
            across[0] = -128;
            across[k * R - 1] = 127;
            let lane_offsets: [i32; R] = std::array::from_fn(|i| i as i32 * 911 - 3000);
            let across_offsets: [i32; R] = std::array::from_fn(|j| 2000 - j as i32 * 613);
            for requant in [
                Requant {
                    mult: 1_222_290_560,
                    shift: 40,
                    zero_point: 0,
                    high: 255,
                    low: 0,
                    flip: 0,
                },
                Requant {
                    mult: 1_563_300_864,
                    shift: 42,
                    zero_point: 117,
                    high: 255,
                    low: 117,
                    flip: 0,
                },
                Requant {
                    mult: 2_000_000_000,
                    shift: 33,
                    zero_point: 255,
                    high: 200,
                    low: 30,
                    flip: 0,
                },
                Requant {
                    mult: 1_563_300_864,
                    shift: 38,
                    zero_point: 100,
                    high: 255,
                    low: 0,
                    flip: 0x80,
                },
                Requant {
                    mult: 1_222_290_560,
                    shift: 36,
                    zero_point: 3,
                    high: 90,
                    low: 3,
                    flip: 0x80,
                },
                Requant {
                    mult: i32::MAX,
                    shift: MAX_SHIFT,
                    zero_point: 255,
                    high: 255,
                    low: 0,
                    flip: 0,
                },
            ] {
                let want: [[u8; R]; R] = std::array::from_fn(|j| {
                    std::array::from_fn(|i| {
                        let dot: i32 = (0..k)
                            .map(|t| i32::from(lanes[t * R + i]) * i32::from(across[t * R + j]))
                            .sum();
                        requant.apply(dot + lane_offsets[i] + across_offsets[j])
                    })
                });
                let (l, a) = (
                    panel_of(&lanes, k, 0, blocks, R),
                    panel_of(&across, k, 0, blocks, R),
                );
                for (name, kernel) in &kernels {
                    let mut got = [[0u8; R]; R];
                    kernel(
                        &l,
                        &a,
                        blocks,
                        &lane_offsets,
                        &across_offsets,
                        &requant,
                        &mut got,
                    );
                    assert_eq!(got, want, "{name} kernel, {R} wide, k {k}, {requant:?}");
                }
            }
        }
    }

    /// The x86 tiles' requantization, 16 and 8 wide at AVX-512 and 8 wide
    /// at AVX-VNNI, each where this CPU runs it, against
    /// [`Requant::apply`] at i32's extremes and around them, at the
    /// smallest and largest shifts, with each way of making the bytes
    /// (saturating unsigned and signed, clamped) and a lower clamp above
    /// the upper.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn vector_requantization_is_tracts_at_the_extremes() {
        let avx512 = Isa::new(crate::Level::Avx512Vnni).is_some();
        let vex = Isa::new(crate::Level::AvxVnni).is_some();
        if !avx512 && !vex {
            eprintln!("no vector requantization on this CPU: nothing compared");
            return;
        }
        let mut values = vec![i32::MIN, i32::MIN + 1, -1, 0, 1, i32::MAX - 1, i32::MAX];
        values.extend(bytes(4 * 57, 7).chunks_exact(4).map(|b| {
            let v = i32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            v >> (v as u32 % 24)
        }));
        let mut cases = Vec::new();
        for (mult, shift) in [
            (1 << 30, 33),
            (i32::MAX, 33),
            (1_500_000_001, 47),
            (i32::MAX, MAX_SHIFT),
        ] {
            for (zero_point, high, low, flip) in [
                (0, 255, 0, 0),
                (255, 255, 17, 0),
                (0, 255, 0, 0x80),
                (200, 255, 200, 0x80),
                (128, 140, 100, 0),
                (7, 90, 3, 0x80),
                (50, 20, 30, 0),
            ] {
                cases.push(Requant {
                    mult,
                    shift,
                    zero_point,
                    high,
                    low,
                    flip,
                });
            }
        }
        for requant in &cases {
            for (row, chunk) in values.chunks(16).enumerate() {
                let v: [i32; 16] = std::array::from_fn(|i| chunk.get(i).copied().unwrap_or(0));
                let want: [u8; 16] = std::array::from_fn(|i| requant.apply(v[i]));
                let zeros = [0i32; 16];
                let mut wide = [[0u8; 16]; 16];
                let mut narrow = [[0u8; 8]; 8];
                // SAFETY: each vector is its 16 or 8 i32's bytes (AVX and
                // AVX-512F loads, where the CPU has the levels').
                let (wide_v, narrow_v) = unsafe {
                    use std::arch::x86_64::{_mm256_loadu_si256, _mm512_loadu_si512};
                    (
                        avx512.then(|| [_mm512_loadu_si512(v.as_ptr().cast()); 16]),
                        [_mm256_loadu_si256(v.as_ptr().cast()); 8],
                    )
                };
                if let Some(wide_v) = wide_v {
                    // SAFETY: the CPU has AVX-512 F, BW, VL and VNNI
                    // (`avx512`).
                    unsafe {
                        x86::w16::requantize(&wide_v, &zeros, &zeros, requant, &mut wide);
                        x86::w8::requantize(&narrow_v, &[0; 8], &[0; 8], requant, &mut narrow);
                    }
                    assert_eq!(wide[5], want, "16 wide, row {row}, {requant:?}");
                    assert_eq!(narrow[3], want[..8], "8 wide, row {row}, {requant:?}");
                }
                if vex {
                    let mut vex_rows = [[0u8; 8]; 8];
                    // SAFETY: the CPU has AVX2 and AVX-VNNI (`vex`).
                    unsafe {
                        x86::w8_vex::requantize(&narrow_v, &[0; 8], &[0; 8], requant, &mut vex_rows)
                    };
                    assert_eq!(vex_rows[3], want[..8], "VEX, row {row}, {requant:?}");
                }
            }
        }
    }

    /// Every pooled tile kernel of this CPU, 8 and 16 wide, against the
    /// largest over the batches of the requantized sums of the unpacked
    /// matrices.
    #[test]
    fn max_tiles_match_the_sums() {
        max_tiles_of_width_match_the_sums(tiles_8);
        max_tiles_of_width_match_the_sums(tiles_16);
    }

    /// The portable pooled tile and those `tiles` gives at every level of
    /// this CPU, `R` wide: 1, 3 and 16 batches, depths of 1 to 6 blocks,
    /// constants on both axes, a scale with a zero point and clamps.
    fn max_tiles_of_width_match_the_sums<const R: usize>(tiles: fn(Isa) -> Tiles<R>) {
        let portable: MaxTileKernel<R> = portable_max_tile::<R>;
        let kernels = every_kernel(R, portable, |isa| tiles(isa).max_kernel);
        let requant = Requant {
            mult: 1_563_300_864,
            shift: 40,
            zero_point: 117,
            high: 250,
            low: 5,
            flip: 0,
        };
        let lane_offsets: [i32; R] = std::array::from_fn(|i| i as i32 * 911 - 3000);
        let across_offsets: [i32; R] = std::array::from_fn(|j| 2000 - j as i32 * 613);
        for (case, (k, batches)) in [(1usize, 3u32), (7, 1), (13, 16), (24, 3), (21, 16)]
            .into_iter()
            .enumerate()
        {
            let blocks = k.div_ceil(4);
            let matrix = |seed: u32| -> Vec<i8> {
                bytes(k * R, seed).into_iter().map(|b| b as i8).collect()
            };
            let pairs: Vec<(Vec<i8>, Vec<i8>)> = (0..batches)
                .map(|d| {
                    (
                        matrix(case as u32 * 50 + d),
                        matrix(case as u32 * 50 + d + 1000),
                    )
                })
                .collect();
            let want: [[u8; R]; R] = std::array::from_fn(|j| {
                std::array::from_fn(|i| {
                    let requantized = pairs.iter().map(|(lanes, across)| {
                        let dot: i32 = (0..k)
                            .map(|t| i32::from(lanes[t * R + i]) * i32::from(across[t * R + j]))
                            .sum();
                        requant.apply(dot + lane_offsets[i] + across_offsets[j])
                    });
                    requantized.max().unwrap_or(0)
                })
            });
            let panels: Vec<(Vec<u8>, Vec<u8>)> = pairs
                .iter()
                .map(|(l, a)| (panel_of(l, k, 0, blocks, R), panel_of(a, k, 0, blocks, R)))
                .collect();
            for (name, kernel) in &kernels {
                let mut got = [[0u8; R]; R];
                let mut pairs = panels.iter().map(|(l, a)| (&l[..], &a[..]));
                kernel(
                    &mut pairs,
                    blocks,
                    &lane_offsets,
                    &across_offsets,
                    &requant,
                    &mut got,
                );
                assert_eq!(
                    got, want,
                    "{name} kernel, {R} wide, k {k}, {batches} batches"
                );
            }
        }
    }

    /// The transposition of every level's 8 x 8 tiles and of the 16 x 16
    /// ones.
    #[test]
    fn transposes() {
        fn check<const R: usize>(transpose: Transpose<R>, name: &str) {
            let rows: [[u8; R]; R] =
                std::array::from_fn(|d| std::array::from_fn(|i| (10 * d + i) as u8));
            let mut got = [[0u8; R]; R];
            transpose(std::array::from_fn(|d| &rows[d]), &mut got);
            for (i, row) in got.iter().enumerate() {
                for (d, &v) in row.iter().enumerate() {
                    assert_eq!(v, (10 * d + i) as u8, "{name}, {R} wide");
                }
            }
        }
        for isa in Isa::supported() {
            check(tiles_8(isa).transpose, &format!("{isa}"));
            check(tiles_16(isa).transpose, &format!("{isa}"));
        }
    }

    /// `matrix` (k x mn, row-major) as one `EagerPackedInput` of
    /// `r`-column `PackedI8K4` panels.
    fn packed(matrix: &[i8], k: usize, r: usize) -> TractResult<EagerPackedInput> {
        let (mn, blocks) = (matrix.len() / k, k.div_ceil(4));
        let bytes: Vec<u8> = (0..mn.div_ceil(r))
            .flat_map(|p| panel_of(matrix, k, p * r, blocks, r))
            .collect();
        Ok(EagerPackedInput {
            fact: PackedExoticFact {
                format: Box::new(PackedI8K4::new(r)),
                k,
                mn: mn.to_dim(),
            },
            packed: Arc::new(tensor1(&bytes).into_blob()?),
            panel_bytes: blocks * block(r),
            mn,
        })
    }

    /// tract's plain int8 panels (its AVX2 kernel's: alignment and a
    /// padding record) packed again are the bytes tract's `PackedI8K4`
    /// packs of the same matrix: depths and widths no multiples of a
    /// block or a panel.
    #[test]
    fn packs_plain_panels_again_as_tract_packs_k4() -> TractResult<()> {
        let plain = PackedFormat::new(DatumType::I8, R, 256).with_end_padding_record(1);
        for (k, mn) in [(3, 5), (13, 20), (36, 17), (8, 8)] {
            let values: Vec<i8> = bytes(k * mn, 7).into_iter().map(|b| b as i8).collect();
            let matrix = tract_ndarray::Array2::from_shape_vec((k, mn), values)?.into_tensor();
            let ours = plain.prepare_one(&matrix, 0, 1)?;
            let ours = ours.downcast_ref::<EagerPackedInput>().context("eager")?;
            let again = packed_again(ours).context("packed again")?;
            let want = PackedI8K4::new(R).prepare_one(&matrix, 0, 1)?;
            let want = want.downcast_ref::<EagerPackedInput>().context("eager")?;
            assert_eq!(
                again.packed.as_bytes(),
                want.packed.as_bytes(),
                "{k} x {mn}"
            );
            assert_eq!((again.panel_bytes, again.mn), (want.panel_bytes, want.mn));
        }
        Ok(())
    }

    /// Products built by hand (constant a, a batched input b) of 8- and
    /// 16-column panels, at each level with tiles for them, in every
    /// output layout `run` tells apart, against
    /// sums of the unpacked matrices: m contiguous (a in the lanes), n
    /// contiguous (b in the lanes), a contiguous batch axis of 16 (a tile's
    /// width of batches transposed together) and of 5 (a byte at a time),
    /// and the maximum over a last batch axis of 16, 5 and 1 (with m or
    /// n contiguous in the output); m 20 and n 17, partial tiles on both
    /// axes; constants per row and per column.
    #[test]
    fn runs_every_layout() -> TractResult<()> {
        for (isa, r) in levels_with_tiles() {
            runs_every_layout_of_width(isa, r, (20, 17, 13), false)?;
        }
        Ok(())
    }

    /// The same with two threads, on products large enough to be split
    /// (`SPLIT_BLOCKS`): along the lanes' panels or the rows', or (each
    /// batch too small to split, all of them not) by batches.
    #[test]
    fn runs_every_layout_on_two_threads() -> TractResult<()> {
        for (isa, r) in levels_with_tiles() {
            runs_every_layout_of_width(isa, r, (300, 250, 64), true)?;
            runs_every_layout_of_width(isa, r, (40, 600, 64), true)?;
            runs_every_layout_of_width(isa, r, (64, 64, 128), true)?;
        }
        Ok(())
    }

    /// Each level of this CPU with tiles, with each width it has them
    /// for; where none has, the best level at both widths (the portable
    /// tiles).
    fn levels_with_tiles() -> Vec<(Isa, usize)> {
        let with_tiles: Vec<(Isa, usize)> = Isa::supported()
            .into_iter()
            .flat_map(|isa| [(isa, 8), (isa, 16)])
            .filter(|&(isa, r)| has_tiles(isa, r))
            .collect();
        if with_tiles.is_empty() {
            return vec![(Isa::best(), 8), (Isa::best(), 16)];
        }
        with_tiles
    }

    fn runs_every_layout_of_width(
        isa: Isa,
        r: usize,
        (m, n, k): (usize, usize, usize),
        two_threads: bool,
    ) -> TractResult<()> {
        let a: Vec<i8> = bytes(k * m, 21).into_iter().map(|b| b as i8).collect();
        let requant = Requant {
            mult: 1_452_839_936,
            shift: 41,
            zero_point: 20,
            high: 250,
            low: 20,
            flip: 0,
        };
        let padded = |len: usize, f: &dyn Fn(usize) -> i32| -> Vec<i32> {
            (0..len.div_ceil(r) * r)
                .map(|i| if i < len { f(i) } else { 0 })
                .collect()
        };
        let row_offsets = padded(m, &|i| i as i32 * 1000 - 4000);
        let col_offsets = padded(n, &|j| 3000 - j as i32 * 700);
        // (m axis, n axis, batch axis, batches, the maximum over them),
        // each with and without a's sums folded into its constants
        let layouts = [
            (1, 2, 0, 3, false),
            (2, 0, 1, 3, false),
            (0, 1, 2, 16, false),
            (0, 1, 2, 5, false),
            (0, 1, 2, 16, true),
            (1, 0, 2, 5, true),
            (0, 1, 2, 1, true),
        ];
        let cases = layouts.into_iter().flat_map(|l| [(l, false), (l, true)]);
        for ((m_axis, n_axis, batch_axis, batches, pooled), fold) in cases {
            let bs: Vec<Vec<i8>> = (0..batches)
                .map(|b| {
                    let values = bytes(k * n, 50 + b as u32);
                    values.into_iter().map(|v| v as i8).collect()
                })
                .collect();
            let values = bs
                .iter()
                .map(|b| Ok(Box::new(packed(b, k, r)?) as Box<dyn MMMInputValue>))
                .collect::<TractResult<TVec<_>>>()?;
            let input =
                PackedMatrixStorage::new_batched(&[batches], values).into_tensor(i8::datum_type());
            let mut c_shape = tvec![0; 3];
            (c_shape[m_axis], c_shape[n_axis], c_shape[batch_axis]) = (m, n, batches);
            let a_panels = packed(&a, k, r)?;
            // The constant a's row sums folded into its constants (used
            // where a is across the tiles and the product not pooled).
            let folded = fold
                .then(|| folded_sums(&row_offsets, &a_panels, r, k))
                .flatten();
            let product = ProductK4 {
                isa,
                r,
                c_shape: c_shape.clone(),
                m_axis,
                n_axis,
                k,
                a: Operand::Const(a_panels),
                b: Operand::Input {
                    slot: 0,
                    mapping: tvec![(batch_axis, 0)],
                },
                row_offsets: row_offsets.clone(),
                col_offsets: col_offsets.clone(),
                folded: [folded, None],
                requant,
                max_over: None,
                packed: None,
            };
            let product = match pooled {
                true => product
                    .with_max_over_last_axis()
                    .context("the maximum over the last axis")?,
                false => product,
            };
            let inputs = [input.into_tvalue()];
            let got = if two_threads {
                crate::on_two_threads(|| product.run(&inputs))?
            } else {
                product.run(&inputs)?
            };
            let out_shape = got.shape().to_vec();
            let got = got.try_as_plain_ram()?;
            let got = got.as_slice::<u8>()?;
            let strides = [out_shape[1] * out_shape[2], out_shape[2], 1];
            let value = |b: &[i8], i: usize, j: usize| {
                let dot: i32 = (0..k)
                    .map(|t| i32::from(a[t * m + i]) * i32::from(b[t * n + j]))
                    .sum();
                requant.apply(dot + row_offsets[i] + col_offsets[j])
            };
            for i in 0..m {
                for j in 0..n {
                    let at = i * strides[m_axis] + j * strides[n_axis];
                    if pooled {
                        let want = bs.iter().map(|b| value(b, i, j)).max();
                        assert_eq!(
                            Some(got[at]),
                            want,
                            "{isa}, {r} wide, {c_shape:?}, pooled: row {i}, column {j}"
                        );
                        continue;
                    }
                    for (batch, b) in bs.iter().enumerate() {
                        assert_eq!(
                            got[at + batch * strides[batch_axis]],
                            value(b, i, j),
                            "{isa}, {r} wide, {c_shape:?}: batch {batch}, row {i}, column {j}"
                        );
                    }
                }
            }
        }
        Ok(())
    }

    /// Inputs that are not what the product was made for: an error
    /// naming the product and the input or operand, no panic.
    #[test]
    fn refuses_other_inputs() -> TractResult<()> {
        let k = 4;
        let a = packed(&[1i8; 4 * 8], k, R)?;
        let product = |b: Operand| ProductK4 {
            isa: Isa::best(),
            r: R,
            c_shape: tvec![8, 8],
            m_axis: 0,
            n_axis: 1,
            k,
            a: Operand::Const(a.clone()),
            b,
            row_offsets: vec![0; 8],
            col_offsets: vec![0; 8],
            folded: [None, None],
            requant: Requant {
                mult: 1 << 30,
                shift: 33,
                zero_point: 0,
                high: 255,
                low: 0,
                flip: 0,
            },
            max_over: None,
            packed: None,
        };
        let input = || Operand::Input {
            slot: 0,
            mapping: tvec![],
        };
        let cases = [
            (product(input()).run(&[]), "ProductK4: no input 0"),
            (
                product(input()).run(&[tensor1(&[0u8; 32]).into_tvalue()]),
                "ProductK4: input 0 is not packed panels",
            ),
            (
                product(Operand::Const(packed(&[1i8; 8 * 8], 8, R)?)).run(&[]),
                "ProductK4: operand b holds 8 x 8",
            ),
        ];
        for (result, want) in cases {
            let error = result.err().with_context(|| format!("accepted: {want}"))?;
            assert!(format!("{error:#}").contains(want), "{error:#}");
        }
        Ok(())
    }

    /// The maximum joins a product only over a last batch axis of at most
    /// [`MAX_POOLED`] batches whose sums and constants fit i32.
    #[test]
    fn pools_only_a_last_batch_axis() -> TractResult<()> {
        let k = 4;
        let product = |c_shape: TVec<usize>, row_offset: i32| ProductK4 {
            isa: Isa::best(),
            r: R,
            c_shape,
            m_axis: 0,
            n_axis: 1,
            k,
            a: Operand::Const(packed(&[1i8; 4 * 8], k, R).expect("packed")),
            b: Operand::Input {
                slot: 0,
                mapping: tvec![(2, 0)],
            },
            row_offsets: vec![row_offset; 8],
            col_offsets: vec![0; 8],
            folded: [None, None],
            requant: Requant {
                mult: 1 << 30,
                shift: 33,
                zero_point: 0,
                high: 255,
                low: 0,
                flip: 0,
            },
            max_over: None,
            packed: None,
        };
        let pooled = |c_shape: TVec<usize>, row_offset| {
            product(c_shape, row_offset)
                .with_max_over_last_axis()
                .and_then(|p| p.max_over)
        };
        assert_eq!(pooled(tvec![8, 8, MAX_POOLED], 0), Some(2));
        assert_eq!(pooled(tvec![8, 8, MAX_POOLED + 1], 0), None, "too many");
        assert_eq!(pooled(tvec![8, 8, 16], i32::MAX - 1000), None, "past i32");
        assert_eq!(pooled(tvec![8, 8], 0), None, "the n axis");
        let twice = product(tvec![8, 8, 16], 0).with_max_over_last_axis();
        assert!(twice.and_then(|p| p.with_max_over_last_axis()).is_none());
        Ok(())
    }

    /// The outputs of `model` run on `x`.
    pub(crate) fn ran(model: TypedModel, x: &Tensor) -> TractResult<TVec<TValue>> {
        model.into_runnable()?.run(tvec!(x.clone().into()))
    }

    /// This CPU's best level where `ProductK4` replaces tract's products
    /// there; else none, said on stderr.
    fn isa_with_tiles() -> Option<Isa> {
        let isa = Isa::best();
        if !has_tiles(isa, 8) {
            eprintln!("ProductK4 does not replace tract's products on this CPU: nothing compared");
            return None;
        }
        Some(isa)
    }

    /// A quantized 2-D convolution as the ONNX importer writes one
    /// (QLinearConv: uint8 input and output, int8 weights, per-tensor
    /// scales), optimised by tract.
    fn quantized_conv(
        input: [usize; 4],
        outputs: usize,
        kernel: [usize; 2],
        strides: [usize; 2],
        padding: PaddingSpec,
        zero_points: (i32, i32),
    ) -> TractResult<TypedModel> {
        quantized_conv_then(input, outputs, kernel, strides, padding, zero_points, false)
    }

    /// The same, then (where `pooled`) the maximum over the last axis as
    /// the export writes it and a cast to i32 after it.
    fn quantized_conv_then(
        input: [usize; 4],
        outputs: usize,
        kernel: [usize; 2],
        strides: [usize; 2],
        padding: PaddingSpec,
        zero_points: (i32, i32),
        pooled: bool,
    ) -> TractResult<TypedModel> {
        let mut model = TypedModel::default();
        let x = model.add_source("x", u8::fact(input))?;
        let conv = (outputs, kernel, strides, padding, zero_points);
        let mut y = tvec![wire_quantized_conv(&mut model, x, "conv", conv)?];
        if pooled {
            let width = model
                .outlet_fact(y[0])?
                .shape
                .as_concrete()
                .context("shape")?[3];
            y = model.wire_node("max", MaxOverLastAxis::tract_pool(outputs, width), &y)?;
            y = model.wire_node("cast", cast(i32::datum_type()), &y)?;
        }
        model.select_output_outlets(&y)?;
        model.into_optimized()
    }

    /// A quantized convolution of `outputs` channels, `kernel`, `strides`,
    /// `padding`, input and output `zero_points`, of the uint8 NCHW
    /// images `x`, into `model` as `name`.
    fn wire_quantized_conv(
        model: &mut TypedModel,
        x: OutletId,
        name: &str,
        conv: QuantizedConv,
    ) -> TractResult<OutletId> {
        wire_dilated_quantized_conv(model, x, name, conv, 1)
    }

    /// A quantized convolution's outputs, kernel, strides, padding and
    /// input and output zero points.
    pub(crate) type QuantizedConv = (usize, [usize; 2], [usize; 2], PaddingSpec, (i32, i32));

    /// The same with the kernel dilated by `dilation` on both axes.
    pub(crate) fn wire_dilated_quantized_conv(
        model: &mut TypedModel,
        x: OutletId,
        name: &str,
        (outputs, kernel, strides, padding, zero_points): QuantizedConv,
        dilation: usize,
    ) -> TractResult<OutletId> {
        let channels = model.outlet_fact(x)?.shape[1].to_usize()?;
        let weights: Vec<i8> = bytes(outputs * channels * kernel[0] * kernel[1], 7)
            .into_iter()
            .map(|b| b as i8)
            .collect();
        let weights = tensor1(&weights).into_shape(&[outputs, channels, kernel[0], kernel[1]])?;
        let bias: Vec<i32> = (0..outputs as i32).map(|o| o * 397 - 4000).collect();
        let consts = [
            weights,
            tensor1(&bias),
            tensor0(zero_points.0),
            tensor0(0.021_3f32),
            tensor0(0i32),
            tensor0(0.003_17f32),
            tensor0(zero_points.1),
            tensor0(0.051_1f32),
        ];
        let mut wires = tvec![x];
        for (i, c) in consts.into_iter().enumerate() {
            wires.push(model.add_const(format!("{name}.c{i}"), c)?);
        }
        let pool_spec = PoolSpec {
            data_format: DataFormat::NCHW,
            kernel_shape: tvec![kernel[0], kernel[1]],
            padding,
            dilations: Some(tvec![dilation, dilation]),
            strides: Some(tvec![strides[0], strides[1]]),
            input_channels: channels,
            output_channels: outputs,
        };
        let conv = Conv::new(pool_spec, KernelFormat::OIHW, 1, Some(u8::datum_type()));
        Ok(model.wire_node(name, conv, &wires)?[0])
    }

    /// A quantized matrix product `expr` of the constant int8 `a` (m x k)
    /// and the uint8 input of `b_shape`, with a bias per column of the
    /// output, optimised by tract.
    fn quantized_product(
        expr: &str,
        m: usize,
        k: usize,
        b_shape: [usize; 2],
    ) -> TractResult<TypedModel> {
        let mut model = TypedModel::default();
        let b = model.add_source("b", u8::fact(b_shape))?;
        let a: Vec<i8> = bytes(m * k, 11).into_iter().map(|b| b as i8).collect();
        let bias: Vec<i32> = (0..m as i32).map(|o| 3000 - o * 211).collect();
        let consts = [
            tensor1(&a).into_shape(&[m, k])?,
            tensor1(&bias),
            tensor0(0i32),
            tensor0(0.003_17f32),
            tensor0(29i32),
            tensor0(0.021_3f32),
            tensor0(5i32),
            tensor0(0.051_1f32),
        ];
        let mut wires: TVec<OutletId> = tvec![];
        for (i, c) in consts.into_iter().enumerate() {
            wires.push(model.add_const(format!("c{i}"), c)?);
        }
        wires.insert(1, b);
        let op = EinSum {
            axes: expr.parse()?,
            operating_dt: i32::datum_type(),
            q_params: Some(u8::datum_type()),
        };
        let y = model.wire_node("product", op, &wires)?;
        model.select_output_outlets(&y)?;
        model.into_optimized()
    }

    /// tract's plans of quantized convolutions and matrix products with
    /// and without [`ProductK4`], byte for byte: 3x3 patches (the output
    /// pixels in the lanes), 1x1 convolutions whose products tract batches
    /// over the last axis (stored a tile's width of batches at a time
    /// where that axis is a multiple of it, a byte at a time where not),
    /// products whose
    /// output has the weights' rows contiguous (constant panels in the
    /// lanes), strides, padding, input and output zero points, m and n not
    /// multiples of 8, depths of odd and even block counts; and 1x1
    /// convolutions with the maximum over the last axis after them: one
    /// pooled product in place of both where tract batches the product
    /// over that axis, the two apart where it makes that axis the
    /// product's n (the longer of the two).
    #[test]
    fn substitute_matches_tract_products() -> TractResult<()> {
        let Some(isa) = isa_with_tiles() else {
            return Ok(());
        };
        let same = PaddingSpec::SameUpper;
        let valid = PaddingSpec::Valid;
        let convs = [
            ([1, 8, 11, 13], 20, [3, 3], [1, 1], same.clone(), (3, 7)),
            ([1, 5, 12, 9], 9, [3, 3], [2, 2], same, (128, 0)),
            ([1, 16, 24, 16], 12, [1, 1], [1, 1], valid.clone(), (0, 90)),
            ([1, 16, 20, 12], 17, [1, 1], [1, 1], valid.clone(), (200, 0)),
            ([1, 64, 9, 1], 70, [1, 1], [1, 1], valid, (17, 3)),
        ];
        let mut cases = vec![];
        for (input, outputs, kernel, strides, padding, zero_points) in convs {
            let model = quantized_conv(input, outputs, kernel, strides, padding, zero_points)?;
            cases.push((
                format!("{input:?} x {outputs} {kernel:?}"),
                model,
                input.to_vec(),
                false,
            ));
        }
        for (input, outputs, zero_points, pooled) in [
            ([1, 16, 24, 16], 12, (0, 90), true),
            ([1, 16, 20, 12], 17, (200, 0), true),
            ([1, 8, 9, 32], 20, (3, 7), false),
        ] {
            let (one, valid) = ([1, 1], PaddingSpec::Valid);
            let model = quantized_conv_then(input, outputs, one, one, valid, zero_points, true)?;
            cases.push((
                format!("{input:?} x {outputs}, the maximum over the last axis"),
                model,
                input.to_vec(),
                pooled,
            ));
        }
        for (expr, m, k, b) in [
            ("mk,kn,m,,,,,,->nm", 20, 40, [40, 13]),
            ("mk,nk,m,,,,,,->nm", 9, 28, [16, 28]),
        ] {
            cases.push((
                expr.to_string(),
                quantized_product(expr, m, k, b)?,
                b.to_vec(),
                false,
            ));
        }
        let mut compared = 0;
        for (name, model, input, pooled) in cases {
            let dot = model
                .nodes()
                .iter()
                .filter_map(|n| n.op_as::<OptMatMul>())
                .any(|op| {
                    let formats = op.mmm.first().and_then(|k| k.packings().get(1).cloned());
                    formats.is_some_and(|(a, b)| {
                        let r =
                            |f: &dyn MMMInputFormat| f.downcast_ref::<PackedI8K4>().map(|f| f.r);
                        r(&*a).is_some_and(|r| has_tiles(isa, r)) && r(&*a) == r(&*b)
                    })
                });
            if !dot {
                // tract's SVE kernels (qemu's default core) read other panels.
                continue;
            }
            let x = tensor1(&bytes(input.iter().product(), 3)).into_shape(&input)?;
            let want = ran(model.clone(), &x)?;
            let mut changed = model;
            substitute(&mut changed, isa);
            let products: Vec<&ProductK4> = changed
                .nodes()
                .iter()
                .filter_map(|n| n.op_as::<ProductK4>())
                .collect();
            let convs = changed
                .nodes()
                .iter()
                .filter(|n| n.op.name() == "ConvK4")
                .count();
            assert_eq!(products.len() + convs, 1, "{name}: one ProductK4 or ConvK4");
            let pooled_here = products.first().is_some_and(|p| p.max_over.is_some());
            assert_eq!(pooled_here, pooled, "{name}: pooled");
            let got = ran(changed, &x)?;
            assert_eq!(got[0], want[0], "{name}");
            compared += 1;
        }
        if compared == 0 {
            eprintln!("tract's int8 products read no PackedI8K4 panels ProductK4 runs on this CPU: nothing compared");
        }
        Ok(())
    }

    /// Two quantized convolutions in a row: where the first is 1x1, its
    /// product writes the second's panels (tract's pack between them
    /// taken in), with tract's bytes: products tract batches over the last
    /// axis, m and n that are no multiples of the tiles, a depth that is no
    /// multiple of four, tiles along either of the panels' axes, panels
    /// narrower than the tiles; after a 3x3 one tract reshapes the output
    /// before its pack, which is left.
    #[test]
    fn writes_the_next_products_panels() -> TractResult<()> {
        let Some(isa) = isa_with_tiles() else {
            return Ok(());
        };
        let (same, valid) = (PaddingSpec::SameUpper, PaddingSpec::Valid);
        let cases = [
            ([1, 8, 11, 13], 20, [3, 3], same, 12, false),
            ([1, 16, 24, 16], 12, [1, 1], valid.clone(), 17, true),
            ([1, 16, 20, 32], 32, [1, 1], valid.clone(), 16, true),
            ([1, 64, 9, 1], 70, [1, 1], valid.clone(), 33, true),
            ([1, 12, 7, 5], 9, [1, 1], valid.clone(), 7, true),
            ([1, 12, 16, 5], 16, [1, 1], valid.clone(), 7, true),
            ([1, 12, 32, 3], 32, [1, 1], valid.clone(), 7, true),
            // Batches too small to split, enough to run in two halves.
            ([1, 64, 24, 64], 64, [1, 1], valid, 16, true),
        ];
        // Images with their channels last, moved first before the
        // convolutions (tract reads PointNet++'s grouped points so): the
        // first product's tiles then run along the second's k.
        let channels_last = [
            ([1, 24, 16, 64], 32, 48, true),
            ([1, 20, 32, 16], 16, 32, true),
        ];
        let channels_last = channels_last
            .into_iter()
            .map(|(input, first, second, wanted)| {
                (
                    input,
                    true,
                    first,
                    [1, 1],
                    PaddingSpec::Valid,
                    second,
                    wanted,
                )
            });
        let cases = cases
            .into_iter()
            .map(|(input, first, kernel, padding, second, wanted)| {
                (input, false, first, kernel, padding, second, wanted)
            })
            .chain(channels_last);
        for (input, last, first, kernel, padding, second, wanted) in cases {
            let case = format!("{input:?} (channels last: {last}) x {first} {kernel:?} x {second}");
            let mut model = TypedModel::default();
            let mut x = model.add_source("x", u8::fact(input))?;
            if last {
                x = model.wire_node("first", AxisOp::Move(3, 1), &[x])?[0];
            }
            let conv = (first, kernel, [1, 1], padding, (3, 7));
            let y = wire_quantized_conv(&mut model, x, "a", conv)?;
            let one = (second, [1, 1], [1, 1], PaddingSpec::Valid, (7, 90));
            let y = wire_quantized_conv(&mut model, y, "b", one)?;
            model.select_output_outlets(&[y])?;
            let model = model.into_optimized()?;
            let x = tensor1(&bytes(input.iter().product(), 3)).into_shape(&input)?;
            let want = ran(model.clone(), &x)?;
            let mut changed = model;
            substitute(&mut changed, isa);
            let packing = changed
                .nodes()
                .iter()
                .filter_map(|n| n.op_as::<ProductK4>())
                .any(|p| p.packed.is_some());
            assert_eq!(packing, wanted, "{case}");
            let got = ran(changed.clone(), &x)?;
            assert_eq!(got[0], want[0], "{case}");
            let got = crate::on_two_threads(|| ran(changed, &x))?;
            assert_eq!(got[0], want[0], "{case} on two threads");
        }
        Ok(())
    }

    /// Float images quantized, a 3x3 and a 1x1 quantized convolution after
    /// it: tract offsets the uint8 values into int8 before each product's
    /// patches or pack. Both offsets are taken in (the quantization and
    /// the first product write int8, no offset is left with a consumer),
    /// with tract's bytes.
    #[test]
    fn takes_in_the_offsets_before_products() -> TractResult<()> {
        let Some(isa) = isa_with_tiles() else {
            return Ok(());
        };
        let input = [1, 8, 11, 13];
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(input))?;
        let x = model.wire_node("quantize", quantize_linear_u8(1.0 / 0.021_3, 3), &[x])?[0];
        let same = PaddingSpec::SameUpper;
        let y = wire_quantized_conv(&mut model, x, "a", (20, [3, 3], [1, 1], same, (3, 7)))?;
        let valid = PaddingSpec::Valid;
        let y = wire_quantized_conv(&mut model, y, "b", (12, [1, 1], [1, 1], valid, (7, 90)))?;
        model.select_output_outlets(&[y])?;
        let model = model.into_optimized()?;
        let offsets = |model: &TypedModel| {
            let offset = |n: &&TypedNode| {
                n.op_as::<ElementWiseOp>()
                    .is_some_and(|op| op.0.downcast_ref::<OffsetU8asI8>().is_some())
            };
            let read = |n: &TypedNode| !n.outputs[0].successors.is_empty();
            model
                .nodes()
                .iter()
                .filter(offset)
                .filter(|n| read(n))
                .count()
        };
        assert_eq!(offsets(&model), 2, "tract's plan");
        let xs: Vec<f32> = (0..input.iter().product::<usize>())
            .map(|i| (i * 37 % 301) as f32 * 0.011 - 0.3)
            .collect();
        let x = tensor1(&xs).into_shape(&input)?;
        let want = ran(model.clone(), &x)?;
        let mut changed = model;
        substitute(&mut changed, isa);
        assert_eq!(offsets(&changed), 0, "offsets left");
        // The 3x3's patches and product are one ConvK4 where it runs.
        let product = |name: &str| {
            let name = if name == "ConvK4" { "ProductK4" } else { name };
            name.to_string()
        };
        let written: Vec<(String, DatumType)> = changed
            .nodes()
            .iter()
            .map(|n| (product(&n.op.name()), n.outputs[0].fact.datum_type))
            .filter(|(name, _)| name == "QuantizeU8" || name == "ProductK4")
            .collect();
        let wanted = [
            ("QuantizeU8", DatumType::I8),
            ("ProductK4", DatumType::I8),
            ("ProductK4", DatumType::U8),
        ];
        let wanted = wanted.map(|(name, dt)| (name.to_string(), dt));
        assert_eq!(written, wanted, "outputs");
        let got = ran(changed, &x)?;
        assert_eq!(got[0], want[0]);
        Ok(())
    }
}
