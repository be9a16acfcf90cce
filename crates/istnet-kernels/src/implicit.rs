//! tract's `Im2col` of a quantized 2-D convolution that keeps the image's
//! size (stride 1, the padding half the dilated kernel) and the int8
//! product after it, as one: [`ConvK4`].
//!
//! [`PatchesK4`] writes the patches as the product's panels: k x
//! positions bytes, nine times the image for a 3x3 kernel (2.65 MB for
//! the upsampling's last 3x3 at 96 x 96), each block of four im2col rows
//! gathered and interleaved for every panel of positions, about as long
//! as the product then takes to read them. Here the image is copied once
//! into planes of four channels per position (each position's four
//! bytes one word, as `PackedI8K4` holds a column's four k values), with
//! pad words for the rows above and below: position q = y·W + x, tap
//! (ky, kx) reads the planes at q + ky·dy·W + kx·dx, so that a tile's
//! block of one group of four channels and one tap, for its 16
//! consecutive positions, is one 64-byte load of the planes, the lanes
//! whose column the tap takes outside the image given the pad value by
//! the load's mask ([`ConvReads`]). The weights are repacked once, their
//! k axis in the same (group, tap, channel) order, and their column sums
//! (the correction for the lanes' flipped sign bits) folded into the
//! output channels' constants. Every other part (the requantization, the
//! stores, the split over two threads) is [`ProductK4`]'s.
//!
//! On x86 with AVX-512 VNNI (16-column panels); elsewhere the two stay
//! apart (the module is x86's alone).

use tract_linalg::mmm::EagerPackedInput;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::{as_op, op_as_typed_op, op_out_of_plan};

use crate::panels::{write_block, Geometry};
use crate::product::{tiles_16, Operand, Panels};
use crate::{Isa, PatchesK4, ProductK4};

/// Positions per tile, output channels per tile.
const R: usize = 16;

/// The widest kernel: a mask per column of taps.
const MAX_COLUMNS: usize = 7;

/// A [`PatchesK4`] and the [`ProductK4`] that reads it alone, as one:
/// the product's tiles read the image's planes of four channels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConvK4 {
    product: ProductK4,
    geometry: Geometry,
    /// The weights' panels of 16 output channels, k in (group of four
    /// input channels, tap, channel) order.
    weights: Vec<u8>,
    /// The output channels' constants with 128 times the weights' column
    /// sums taken out, zeros past the channels to a whole tile.
    across_offsets: Vec<i32>,
    /// The node's input holding the image.
    input: usize,
    /// The node's input holding the pad value, if any (else zero).
    pad: Option<usize>,
}

/// Where one tile reads the planes: from `first`, each group of four
/// channels `group_bytes` on, each tap at its offset with its column's
/// mask, `pad` in the masked lanes.
pub(crate) struct ConvReads<'t> {
    pub(crate) first: usize,
    pub(crate) group_bytes: usize,
    pub(crate) groups: usize,
    pub(crate) taps: &'t [(usize, usize)],
    /// The largest tap offset.
    last: usize,
    pub(crate) masks: [u16; MAX_COLUMNS],
    pub(crate) pad: u8,
}

impl ConvReads<'_> {
    /// One past the last byte the tile reads.
    pub(crate) fn end(&self) -> usize {
        self.first + self.groups.saturating_sub(1) * self.group_bytes + self.last + 4 * R
    }
}

/// The input slots of a product's node that a [`ConvK4`] reads
/// otherwise, and what each then reads (the image, the pad value if any).
type Rewires = [(usize, Option<OutletId>); 2];

impl ConvK4 {
    /// The replacement for `product`, the operator of `node` in `model`,
    /// and the node of the [`PatchesK4`] it takes in, where its patches
    /// are that node's output and the convolution one this kernel runs;
    /// with the input slots to rewire: `(image slot, image, pad slot,
    /// pad)`.
    pub(crate) fn replacing(
        model: &TypedModel,
        node: &TypedNode,
        product: &ProductK4,
    ) -> Option<(ConvK4, usize, Rewires)> {
        if !product.isa.avx512_vnni()
            || product.r != R
            || product.max_over.is_some()
            || product.packed.is_some()
        {
            return None;
        }
        let Operand::Input { slot, .. } = &product.b else {
            return None;
        };
        let patches_node = model.node(node.inputs.get(*slot)?.node);
        let g = patches_node.op_as::<PatchesK4>()?.geometry().clone();
        let [h, w] = g.input;
        let same = (0..2).all(|a| {
            g.strides[a] == 1
                && g.output[a] == g.input[a]
                && 2 * g.padding[a] == (g.kernel[a] - 1) * g.dilations[a]
        });
        let shape = &product.c_shape;
        // Output channels, then positions, after axes of one batch (tract
        // adds one of the group, of length 1): batch b's outputs from
        // b·O·H·W.
        let rank = shape.len();
        let leading = &shape[..rank.saturating_sub(2)];
        let layout = rank >= 2
            && (product.m_axis, product.n_axis) == (rank - 2, rank - 1)
            && leading.iter().product::<usize>() == g.batches
            && leading.iter().filter(|&&d| d > 1).count() <= 1;
        if !same
            || !layout
            || g.kernel[1] > MAX_COLUMNS
            || g.input_strides != [w, 1]
            || shape[product.n_axis] != h * w
        {
            return None;
        }
        let weights = product.a.constant(model, node)?;
        let outputs = shape[product.m_axis];
        if weights.mn != outputs || weights.fact.k != g.k() {
            return None;
        }
        let (repacked, sums) = repacked(&weights, &g)?;
        let across_offsets = product
            .row_offsets
            .iter()
            .zip(sums.iter().chain(std::iter::repeat(&0)))
            .map(|(&offset, &sum)| offset.wrapping_sub(sum.wrapping_mul(128)))
            .collect();
        let image = *patches_node.inputs.first()?;
        let pad = patches_node.inputs.get(1).copied();
        // The pad value takes the weights' slot where they were an input
        // (the weights are taken in), else the next one.
        let pad_slot = match &product.a {
            Operand::Input { slot, .. } => *slot,
            Operand::Const(_) => node.inputs.len(),
        };
        let conv = ConvK4 {
            product: product.clone(),
            geometry: g,
            weights: repacked,
            across_offsets,
            input: *slot,
            pad: pad.map(|_| pad_slot),
        };
        Some((
            conv,
            patches_node.id,
            [(*slot, Some(image)), (pad_slot, pad)],
        ))
    }

    /// Groups of four input channels.
    fn groups(&self) -> usize {
        self.geometry.channels.div_ceil(4)
    }

    /// Positions of one group's plane: the image's and, before and after
    /// it, those the taps reach (and a tile's past the image's end).
    fn positions(&self) -> (usize, usize) {
        let g = &self.geometry;
        let before = g.padding[0] * g.input[1] + g.padding[1];
        (before, before + g.mn() + before + R)
    }

    /// The output for `inputs`.
    pub fn run(&self, inputs: &[TValue]) -> TractResult<Tensor> {
        let g = &self.geometry;
        let image = inputs
            .get(self.input)
            .context("ConvK4: no image input")?
            .try_as_plain_ram()?;
        let image = image.as_bytes();
        g.check(image, "ConvK4")?;
        let pad = match self.pad {
            Some(slot) => *inputs
                .get(slot)
                .context("ConvK4: no pad input")?
                .try_as_plain_ram()?
                .as_bytes()
                .first()
                .context("ConvK4: empty pad value")?,
            None => 0,
        };
        let hw = g.mn();
        let outputs = self.product.c_shape[self.product.m_axis];
        let (before, positions) = self.positions();
        let group_bytes = 4 * positions;
        let [kh, kw] = g.kernel;
        let [dy, dx] = g.dilations;
        let taps: TVec<(usize, usize)> = (0..kh * kw)
            .map(|t| (4 * ((t / kw) * dy * g.input[1] + (t % kw) * dx), t % kw))
            .collect();
        let last = taps.iter().map(|t| t.0).max().unwrap_or(0);
        let layout = self
            .product
            .layout(tiles_16(self.product.isa), false, (1, hw));
        let lane_offsets = layout.lane_offsets;
        let across_offsets: &[[i32; R]] = self.across_offsets.as_chunks().0;
        let panel_bytes = 64 * self.groups() * taps.len();
        // SAFETY: every byte is written: each batch's tiles cover its
        // output channels and positions (`Layout::store`), once.
        let mut c = unsafe { Tensor::uninitialized::<u8>(&self.product.c_shape)? };
        let mut bytes = c.try_as_plain_ram_mut()?;
        let out = bytes.as_slice_mut::<u8>()?;
        let mut planes = vec![pad; self.groups() * group_bytes];
        // The same for every batch and output channel panel.
        let masks: Vec<[u16; MAX_COLUMNS]> =
            (0..hw.div_ceil(R)).map(|lp| self.masks(lp * R)).collect();
        let (lanes, across) = (Panels::<R>::columns(hw), Panels::<R>::columns(outputs));
        for (batch, out) in out.chunks_exact_mut(outputs * hw).enumerate() {
            self.fill(image, batch, pad, before, group_bytes, &mut planes);
            layout.store(&lanes, &across, 1, out, |lp, ap, tile| {
                let reads = ConvReads {
                    first: 4 * lp * R,
                    group_bytes,
                    groups: self.groups(),
                    taps: &taps,
                    last,
                    masks: masks[lp],
                    pad,
                };
                let weights = &self.weights[ap * panel_bytes..(ap + 1) * panel_bytes];
                self.tile(
                    &planes,
                    &reads,
                    weights,
                    &lane_offsets[lp],
                    &across_offsets[ap],
                    &layout.requant,
                    tile,
                );
            })?;
        }
        // SAFETY: int8 has uint8's size, and every byte is an int8 value.
        unsafe { c.set_datum_type(self.product.output_type()) };
        Ok(c)
    }

    /// The tile of `reads` and `weights` into `tile`.
    #[allow(clippy::too_many_arguments)]
    fn tile(
        &self,
        planes: &[u8],
        reads: &ConvReads,
        weights: &[u8],
        lane_offsets: &[i32; R],
        across_offsets: &[i32; R],
        requant: &crate::product::Requant,
        tile: &mut [[u8; R]; R],
    ) {
        // SAFETY: a ConvK4 exists only at avx512vnni (`replacing`), which
        // exists only where the CPU has AVX-512 F, BW, VL and VNNI.
        unsafe {
            crate::product::conv_tile(
                planes,
                reads,
                weights,
                lane_offsets,
                across_offsets,
                requant,
                tile,
            )
        }
    }

    /// For each column of taps, the lanes of the 16 positions from
    /// `first` whose column that tap reads inside the image.
    fn masks(&self, first: usize) -> [u16; MAX_COLUMNS] {
        let g = &self.geometry;
        let width = g.input[1];
        // Each lane's column, from one division.
        let mut columns = [0usize; R];
        let mut x = first % width;
        for column in &mut columns {
            *column = x;
            x = if x + 1 == width { 0 } else { x + 1 };
        }
        let mut masks = [0u16; MAX_COLUMNS];
        for (kx, mask) in masks.iter_mut().enumerate().take(g.kernel[1]) {
            // Lane i reads column x_i + kx·dx − padding, inside the image
            // for x_i in low..high.
            let low = g.padding[1].saturating_sub(kx * g.dilations[1]);
            let high = (width + g.padding[1])
                .saturating_sub(kx * g.dilations[1])
                .min(width);
            for (i, &x) in columns.iter().enumerate() {
                if (low..high).contains(&x) {
                    *mask |= 1 << i;
                }
            }
        }
        masks
    }

    /// Batch `batch` of `image` into the planes (each group's
    /// `group_bytes`, the image's positions from `before`), four
    /// channels a word, the last group's missing channels `pad`.
    fn fill(
        &self,
        image: &[u8],
        batch: usize,
        pad: u8,
        before: usize,
        group_bytes: usize,
        planes: &mut [u8],
    ) {
        let g = &self.geometry;
        let hw = g.mn();
        let pads = vec![pad; hw];
        let channel = |c: usize| {
            let from = batch * g.batch_stride + c * g.channel_stride;
            image.get(from..from + hw).filter(|_| c < g.channels)
        };
        for (group, plane) in planes.chunks_exact_mut(group_bytes).enumerate() {
            let rows: [&[u8]; 4] = std::array::from_fn(|i| channel(4 * group + i).unwrap_or(&pads));
            let words = &mut plane[4 * before..4 * (before + hw)];
            let (blocks, tail) = words.as_chunks_mut::<{ 4 * R }>();
            for (b, block) in blocks.iter_mut().enumerate() {
                let columns = rows.map(|row| row[b * R..][..R].first_chunk::<R>());
                if let [Some(a), Some(b), Some(c), Some(d)] = columns {
                    write_block([a, b, c, d], block);
                }
            }
            let done = R * blocks.len();
            for (i, word) in tail.as_chunks_mut::<4>().0.iter_mut().enumerate() {
                *word = rows.map(|row| row[done + i]);
            }
        }
    }
}

/// The weights' panels (PackedI8K4, 16 columns, k = channel × tap) with
/// k in (group of four channels, tap, channel) order, the channels past
/// the last zero; and each output channel's sum of its weights.
fn repacked(weights: &EagerPackedInput, g: &Geometry) -> Option<(Vec<u8>, Vec<i32>)> {
    let taps = g.kernel[0] * g.kernel[1];
    let groups = g.channels.div_ceil(4);
    let (outputs, panels) = (weights.mn, weights.mn.div_ceil(R));
    let bytes = weights.packed.as_bytes();
    let panel_bytes = 64 * groups * taps;
    let mut out = vec![0u8; panels * panel_bytes];
    let mut sums = vec![0i32; outputs];
    for (o, sum) in sums.iter_mut().enumerate() {
        for c in 0..g.channels {
            for t in 0..taps {
                let k = c * taps + t;
                let from = (o / R) * weights.panel_bytes + (k / 4) * 4 * R + (o % R) * 4 + k % 4;
                let value = *bytes.get(from)?;
                let to = (o / R) * panel_bytes + ((c / 4) * taps + t) * 4 * R + (o % R) * 4 + c % 4;
                out[to] = value;
                *sum += i32::from(value as i8);
            }
        }
    }
    Some((out, sums))
}

impl Op for ConvK4 {
    fn name(&self) -> StaticName {
        "ConvK4".into()
    }

    op_as_typed_op!();
}

impl EvalOp for ConvK4 {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        Ok(tvec!(self.run(&inputs)?.into_tvalue()))
    }
}

impl TypedOp for ConvK4 {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let shape = self.product.output_shape();
        Ok(tvec!(self.product.output_type().fact(&*shape)))
    }

    as_op!();
}

/// Puts a [`ConvK4`] in place of each [`ProductK4`] whose patches a
/// [`PatchesK4`] read by it alone writes (not an output of `model`),
/// where the convolution is one it runs: the product's node
/// then reads the image and the pad value, and the patches' node is left
/// without consumers. Returns how many products changed.
pub(crate) fn patches_taken_in(model: &mut TypedModel, isa: Isa) -> usize {
    let mut changed = 0;
    if !isa.avx512_vnni() {
        return 0;
    }
    for id in 0..model.nodes().len() {
        let node = model.node(id);
        let Some(found) = node
            .op_as::<ProductK4>()
            .and_then(|product| ConvK4::replacing(model, node, product))
        else {
            continue;
        };
        let (conv, patches, rewires) = found;
        let patches_out = OutletId::new(patches, 0);
        let alone = model.node(patches).outputs[0].successors.len() == 1
            && !model.outputs.contains(&patches_out);
        if !alone {
            continue;
        }
        let fact = &model.node(id).outputs[0].fact;
        let same = conv
            .output_facts(&[])
            .ok()
            .and_then(|f| f.first().cloned())
            .is_some_and(|f| {
                (f.datum_type, f.shape.as_concrete()) == (fact.datum_type, fact.shape.as_concrete())
            });
        if !same {
            continue;
        }
        let rewired = rewires.iter().all(|&(slot, outlet)| match outlet {
            Some(outlet) => model.add_edge(outlet, InletId::new(id, slot)).is_ok(),
            None => true,
        });
        if rewired {
            model.node_mut(id).op = Box::new(conv);
            changed += 1;
        }
    }
    changed
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::product::tests::{bytes, ran, wire_dilated_quantized_conv};
    use crate::substitute;
    use tract_onnx::tract_core::ops::cnn::PaddingSpec;

    /// tract's plans of quantized convolutions that keep the image's size,
    /// with its `Im2col` and product and with one [`ConvK4`] in their
    /// place, byte for byte: dilations 1, 2 and 4 (the ResNet's layer3
    /// and layer4), widths under, over and a multiple of a tile's 16
    /// positions (the masks' rows wrapping inside a tile), input channels
    /// not a multiple of four (the last group's pad channels), output
    /// channels not a multiple of 16, 1x3 and 3x1 kernels, two images,
    /// input zero points 0 and not (the pad value). Then a second 3x3
    /// after each, whose input the first writes in int8 (tract's offset
    /// taken in): two ConvK4s. Each on one thread and on two (the last
    /// case's tiles enough to split).
    #[test]
    fn matches_tract_patches_and_product() -> TractResult<()> {
        let isa = Isa::best();
        if !isa.avx512_vnni() {
            eprintln!("no ConvK4 without AVX-512 VNNI: nothing compared");
            return Ok(());
        }
        let cases = [
            ([1, 8, 11, 13], 20, [3, 3], 1, (3, 7)),
            ([2, 5, 12, 12], 16, [3, 3], 2, (0, 90)),
            ([1, 12, 12, 12], 33, [3, 3], 4, (131, 5)),
            ([1, 16, 6, 32], 40, [3, 3], 1, (77, 0)),
            ([1, 3, 9, 7], 17, [1, 3], 1, (200, 12)),
            ([1, 4, 20, 5], 18, [3, 1], 2, (1, 1)),
            ([1, 32, 24, 24], 64, [3, 3], 1, (9, 100)),
        ];
        for (input, outputs, kernel, dilation, zero_points) in cases {
            for chained in [false, true] {
                let case = format!(
                    "{input:?} x {outputs} {kernel:?} dilation {dilation}, chained {chained}"
                );
                let padding = |kernel: [usize; 2]| {
                    let pad: TVec<usize> = kernel.iter().map(|k| (k - 1) / 2 * dilation).collect();
                    PaddingSpec::Explicit(pad.clone(), pad)
                };
                let mut model = TypedModel::default();
                let x = model.add_source("x", u8::fact(input))?;
                let conv = (outputs, kernel, [1, 1], padding(kernel), zero_points);
                let mut y = wire_dilated_quantized_conv(&mut model, x, "a", conv, dilation)?;
                if chained {
                    let next = (24, [3, 3], [1, 1], padding([3, 3]), (zero_points.1, 40));
                    y = wire_dilated_quantized_conv(&mut model, y, "b", next, dilation)?;
                }
                model.select_output_outlets(&[y])?;
                let model = model.into_optimized()?;
                let x = tensor1(&bytes(input.iter().product(), 5)).into_shape(&input)?;
                let want = ran(model.clone(), &x)?;
                let mut changed = model;
                substitute(&mut changed, isa);
                let convs = changed
                    .nodes()
                    .iter()
                    .filter(|n| n.op_is::<ConvK4>())
                    .count();
                assert_eq!(convs, 1 + usize::from(chained), "{case}: ConvK4s");
                let two = crate::on_two_threads(|| ran(changed.clone(), &x))?;
                assert_eq!(two[0], want[0], "{case}, on two threads");
                let got = ran(changed, &x)?;
                assert_eq!(got[0], want[0], "{case}");
            }
        }
        Ok(())
    }
}
