//! f32 convolutions of stride 1, 3x3 that keep the image's size and 1x1,
//! and the strided ones of an image's few channels, computed directly on
//! x86 instead of as tract's matrix products: [`DirectConv`].
//!
//! tract 0.23 runs every 3x3 convolution of the RGB extractor but the
//! strided ones (the ResNet blocks, the dilated ones, the upsampling
//! blocks) as a product of the weights with patches it gathers panel by
//! panel (its lazy im2col), where ONNX Runtime convolves directly. Here
//! each input channel is copied once into a plane of its rows
//! between d·W + d zeros before and as many after (d the dilation, also
//! the padding on every side), so every tap of the kernel is one fixed
//! offset into the plane: output position q = y·W + x reads
//! `plane[q + ky·d·W + kx·d]` for tap (ky, kx), a zero above or below the
//! image. A tile of eight output channels by a run of positions is then,
//! per input channel and tap, eight broadcast weights times unaligned
//! vector loads of the plane, all sums in registers. A tap left or right
//! of the centre would read, at the image's edge columns, the end of the
//! row above or the start of the row below: its loads are masked there
//! (the lanes read zero), by a mask per tile and column of taps. A tile
//! whose positions all lie in the image's first (last) d rows skips the
//! top (bottom) row of taps, which reads only the zeros above (below)
//! the image there: at 12 x 12 with dilation 4, two tiles of four rows
//! in three sum six taps, not nine. Every
//! computed position is an output position: padding columns in the
//! planes, computed and dropped, were a quarter of the positions at 12 x
//! 12. A tap's vector whose lanes its column's or row's mask clears all
//! is neither read nor summed (and its rows are filled as one run). With
//! dilation 4 and AVX-512's 16 lanes the image goes by its phases
//! ([`Geometry::phases`]): the 16 images of every fourth pixel, side by
//! side, each position's 16 phases one vector, so that a tap reads the
//! image for a whole vector or not at all, and only the taps inside the
//! image are summed (layer4's 12 x 12: 49 vectors' taps of 63), its runs
//! of four pixels copied in and out as arrays.
//!
//! A large image's planes and sums outgrow the core's L2 (2.4 MB for
//! 32 to 32 channels at 96 x 96): its positions go by bands of whole
//! tiles, each band's planes their window of the image's (the rows a
//! band's taps read above and below it included) and its sums copied
//! out before the next band's.
//!
//! A 1x1 convolution (tract's declutter makes it a product of the weights
//! `[O, I]` with the input's channels, then an addition of the bias) is
//! the same with one tap and no padding, each channel one row. tract runs
//! those with its tiles along the output channels, which are the output's
//! strided axis: where the input channels are few (32 to 64 channels at
//! 96 x 96, the grouped points' second layers) each tile's stores, one
//! value at a time, outweigh its multiply-adds.
//!
//! A 1x1 convolution over a `Concat` (the estimators' layers on the
//! concatenated features, the pyramid pooling's bottleneck) tract's
//! declutter makes one product per concatenated input, of its slice of
//! the weights, and a chain of additions: five products of 64 channels
//! and four passes over the sums for the main estimator's first layer.
//! Here that sum is one convolution that reads the inputs in turn (its
//! pieces of the input channels), each chunk of channels within one
//! input: the same sums, added in another order.
//!
//! The bias of a 1x1 convolution, and a ReLU or a PReLU of one slope
//! right after any of them, are applied as the sums are copied out
//! ([`Activation`]): tract fuses those into its products' tiles, and left
//! to tract after this kernel each would be one more pass over the
//! output. An `Add` of another input before the activation (a ResNet
//! block's shortcut, the feature propagation's sum of its two inputs'
//! products, the estimators' per-object term of one value per channel)
//! is taken in too: each span's outputs, still in cache, plus that
//! input, then activated (left to tract, an `Add` and a `Max` of their
//! own: 13 nodes of the edge graph).
//!
//! A strided convolution of few input channels (the ResNet stem's 7x7,
//! stride 2, on the RGB crop) is a 1x1 convolution of its windows
//! ([`Patches`]): per span of output positions, each window offset of
//! each channel is one plane, copied from the rows' phases (every second
//! pixel, for stride 2), and the 1x1 tiles sum them. tract gathers those
//! windows panel by panel for its product, after a pass that pads the
//! image.
//!
//! A max pool over the whole last axis right after a 1x1 convolution (and
//! its activation) is taken in too: PointNet++'s max over the K
//! neighbours of each centroid, `[1, C, M, K]` to `[1, C, M, 1]`, is then
//! the copy out's max over each run of K sums, and the convolution's
//! output is never written.
//!
//! A graph's weights come from memory, layer by layer (9.4 MB for the
//! edge graph), where the hardware's prefetchers do not reach ahead of a
//! layer: each convolution prefetches into L2 the weights of the one the
//! plan runs next ([`prefetch_next`]), a share before each tile.
//!
//! A batch's images (NCHW, or a 1x1 convolution's images, the leading
//! axes before its channels: [`Layout::Channels`]) go one after the
//! other. Inside [`on_two_threads`](super::on_two_threads), a
//! convolution of enough work runs in two halves, the second on the
//! kernels' helper thread (the `helper` module), the first on the calling
//! thread: a batch's images in two, or one image's blocks of output
//! channels (the planes filled by both), or an odd batch's images in
//! pairs and then the last one's blocks; each half's sums are what one
//! thread's would be, bit for bit (`SPLIT_IMAGES_WORK`,
//! `SPLIT_BLOCKS_WORK`).
//!
//! On aarch64 tract's float products stay: its int8 graphs are the ones
//! to ship there (docs/MODEL.md), and the portable tile here is slower
//! than tract's NEON kernels.

use std::cell::RefCell;
use std::ops::Range;
use std::sync::Arc;

use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cnn::conv::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::cnn::{MaxPool, PaddingSpec};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math::{Add, Max, Min, Mul};
use tract_onnx::tract_core::ops::nn::DataFormat;
use tract_onnx::tract_core::{as_op, op_as_typed_op};

use super::strided;
use super::transpose::transpose;
use super::{at_once, constant_input, on_two, Replacement};
use crate::Isa;

mod geometry;
mod matching;
#[cfg(test)]
mod tests;
mod threading;
mod tiles;
#[cfg(target_arch = "x86_64")]
mod x86;

pub use geometry::Patches;
use geometry::*;
pub(crate) use matching::activation_after;
use matching::*;
pub(super) use matching::{prefetch_next, replacing};
use threading::*;
use tiles::*;

/// Output channels per tile; the weights are stored by blocks of as many.
const BLOCK: usize = 8;

/// Multiply-adds of a batch's convolution below which it runs on one
/// thread, even inside `on_two_threads`: below it the handoff to the
/// kernels' helper thread and the halves' colder caches cost about what
/// the split saves.
const SPLIT_IMAGES_WORK: usize = 1 << 20;

/// The same for one image, whose blocks of output channels are split:
/// both halves fill the planes, so the smallest lose
/// (`examples/tract_check --threads 2 --profile`: 0.52-0.7 of one
/// thread's time from the 12 x 12 convolutions of 128 channels up,
/// 1.2-1.4 for the 1x1 convolutions of about 2^20).
const SPLIT_BLOCKS_WORK: usize = 1 << 21;

/// Side of a 3x3 kernel, the largest here.
const MAX_SIDE: usize = 3;

/// Taps of a 3x3 kernel, the most a convolution here has.
const MAX_TAPS: usize = MAX_SIDE * MAX_SIDE;

/// The column (kx) of tap `t` of a kernel of `taps` taps, by rows.
const fn column_of(t: usize, taps: usize) -> usize {
    if taps == 1 {
        0
    } else {
        t % MAX_SIDE
    }
}

/// The row (ky) of tap `t` of a kernel of `taps` taps, by rows.
const fn row_of(t: usize, taps: usize) -> usize {
    if taps == 1 {
        0
    } else {
        t / MAX_SIDE
    }
}

/// Positions per pass of the tiles in a 1x1 convolution: the planes and
/// sums of the edge graph's largest (32 to 64 channels at 96 x 96) stay in
/// the core's cache, where the whole image's (3.5 MB) went to memory and
/// back. A multiple of every tile, so that only the last span computes
/// positions past its end.
const SPAN: usize = 576;

/// Positions below which a 1x1 convolution is summed per position, not
/// by tiles (masked past the positions): where the pyramid pooling's
/// 128 to 128 channels were faster per position in per-node timings.
const NARROW: usize = 16;

/// Most input channels of a strided convolution computed by its windows
/// ([`Patches`]): an image's (the ResNet stem's 7x7, stride 2, on RGB).
/// With more channels tract's own product is as fast (the first strided
/// 3x3 of the ResNet, 32 to 64 channels at 24 x 24).
const PATCHES_CHANNELS: usize = 4;

/// Bytes of a 3x3 convolution's planes and sums per band of its
/// positions, a quarter of this core's L2: the edge graph's largest (32
/// to 32 channels at 96 x 96, 2.4 MB of planes and sums) in five bands
/// (`cargo bench --bench kernels -- direct_conv`; bands of 256 KB to 1
/// MB alike).
const BAND: usize = 512 << 10;

/// The dilation taken by phases ([`Geometry::phases`]): its 4 x 4 are
/// AVX-512's 16 lanes.
const PHASED: usize = 4;

/// Input channels per pass over the positions: 64 channels' planes
/// around a tile and their weights stay in the core's caches.
const CHUNK: usize = 64;

/// `out` from `values` of the same length (an output row's worth), by
/// vectors of 16 inline: `copy_from_slice`'s call to `memcpy` costs more
/// than such a copy.
pub(super) fn copy_short(out: &mut [f32], values: &[f32]) {
    let (chunks, rest) = out.as_chunks_mut::<16>();
    let (whole, tail) = values.as_chunks::<16>();
    for (out, values) in chunks.iter_mut().zip(whole) {
        *out = *values;
    }
    for (out, &value) in rest.iter_mut().zip(tail) {
        *out = value;
    }
}

/// A convolution of f32 values, one group, with a bias per output
/// channel: 3x3 of stride 1 on NCHW (or CHW) images, padded by its
/// dilation on every side (so the output has the input's height and
/// width), 1x1 on channels of contiguous positions (of one input or
/// several, concatenated), or 1x1 on a strided convolution's windows
/// ([`Patches`]).
#[derive(Debug, Clone, PartialEq)]
pub struct DirectConv {
    /// The kernel's side: 3 or 1.
    side: usize,
    /// Spacing of the kernel's taps, and the padding on every side (0 for
    /// 1x1).
    dilation: usize,
    channels_in: usize,
    /// The input channels of each input, `channels_in` in all: a 1x1
    /// convolution of several inputs is one over their concatenation
    /// (see [`replacing`]).
    pieces: TVec<usize>,
    channels_out: usize,
    layout: Layout,
    /// What the sums go through on their way out.
    activation: Activation,
    /// Where a 1x1 convolution's activated sums go through a max over
    /// each run of this many consecutive positions (PointNet++'s max over
    /// the K neighbours, taken in), K.
    pooled: Option<usize>,
    /// `[block][input channel][tap][BLOCK]`, zero past `channels_out`.
    weights: Arc<Vec<f32>>,
    /// One per output channel, zero past `channels_out`.
    bias: Arc<Vec<f32>>,
    /// Bytes of a 3x3 convolution's planes and sums per band of its
    /// positions: [`BAND`] but in tests.
    band: usize,
    /// Where the output is added to an input after the pieces' (a
    /// ResNet block's shortcut, the other terms of a split sum) before
    /// the activation, how that input lines up with the output.
    added: Option<Added>,
    /// The weights of the convolution tract's plan runs next
    /// ([`prefetch_next`]), fetched into L2 across this one's tiles: a
    /// graph's weights (9.4 MB for the edge graph) come from memory,
    /// which the hardware's prefetchers do not reach ahead of a layer.
    next: Option<Arc<Vec<f32>>>,
    /// The instructions of its tiles (and of the copies in and out).
    isa: Isa,
}

/// How a [`DirectConv`]'s added input lines up with its output, whose
/// channels come first: value for value, or one value per output channel
/// (a per-object term broadcast over the positions).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Added {
    Same,
    PerChannel,
}

impl Eq for DirectConv {}

/// The activation a [`DirectConv`] applies to its sums, computed as
/// tract computes the operators it takes in (NaN gives 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Activation {
    None,
    /// max(x, 0): tract's `Max` with a constant zero.
    Relu,
    /// max(x, 0) + slope · min(x, 0): tract's `Max` and `Min` with a
    /// constant zero, the `Mul` of the second by a constant, their `Add`
    /// (a PReLU of one slope, exported as two clips).
    PRelu {
        slope: f32,
    },
}

impl Activation {
    /// The activation of one sum.
    pub(crate) fn apply(self, sum: f32) -> f32 {
        match self {
            Activation::None => sum,
            Activation::Relu => sum.max(0.0),
            Activation::PRelu { slope } => sum.max(0.0) + slope * sum.min(0.0),
        }
    }
}

/// How a [`DirectConv`]'s input and output are laid out.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Layout {
    /// Images, with a batch axis first (NCHW) or one image (CHW); the
    /// output has the input's shape but for its channels.
    Images { batched: bool },
    /// `images` groups of channels and positions, one after the other
    /// (a batch of objects: the leading axes before the channels of both
    /// input and output, where one of them has its channels first), each
    /// its channels first, its positions contiguous, or, where
    /// `input_channels_last`, each position its channels contiguous; the
    /// output of `output_shape`, each image's channels first or
    /// (`output_channels_last`) last likewise.
    Channels {
        images: usize,
        output_shape: TVec<usize>,
        input_channels_last: bool,
        output_channels_last: bool,
    },
    /// Images with a batch axis first (NCHW) or one image (CHW) whose
    /// convolution's windows are the input channels of a 1x1 one: the
    /// output has the patches' positions, its channels first.
    Patches(Patches),
}

thread_local! {
    /// The phases of the rows a span of [`Patches`] reads.
    static PHASES: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };

    /// The planes and sums of the convolutions this thread runs, reused
    /// from one to the next (grown to the largest).
    static SCRATCH: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

impl DirectConv {
    /// The convolution with OIHW `weights` (`channels_out` x `channels_in`
    /// x `side` x `side`) and `bias` (one value per output channel, or one
    /// for all), in the tiles of `isa`.
    pub fn new(
        side: usize,
        dilation: usize,
        weights: &[f32],
        bias: &[f32],
        (channels_out, channels_in): (usize, usize),
        layout: Layout,
        isa: Isa,
    ) -> TractResult<DirectConv> {
        let taps = side * side;
        ensure!(
            weights.len() == channels_out * channels_in * taps
                && (bias.len() == channels_out || bias.len() == 1)
                && ((side == 3 && dilation > 0) || (side == 1 && dilation == 0)),
            "DirectConv: {} weights and {} biases for {channels_out} x {channels_in} x {side} x {side}, dilation {dilation}",
            weights.len(),
            bias.len()
        );
        let blocks = channels_out.div_ceil(BLOCK);
        let mut packed = vec![0.0; blocks * channels_in * taps * BLOCK];
        for (o, kernel) in weights.chunks_exact(channels_in * taps).enumerate() {
            let block = o / BLOCK * channels_in * taps * BLOCK;
            for (i, w) in kernel.iter().enumerate() {
                packed[block + i * BLOCK + o % BLOCK] = *w;
            }
        }
        let mut padded_bias = vec![0.0; blocks * BLOCK];
        for (o, b) in padded_bias.iter_mut().take(channels_out).enumerate() {
            *b = if bias.len() == 1 { bias[0] } else { bias[o] };
        }
        Ok(DirectConv {
            side,
            dilation,
            channels_in,
            pieces: tvec![channels_in],
            channels_out,
            layout,
            activation: Activation::None,
            pooled: None,
            weights: Arc::new(packed),
            bias: Arc::new(padded_bias),
            band: BAND,
            added: None,
            next: None,
            isa,
        })
    }

    /// The convolution for tract's `conv` at `node` of a decluttered
    /// `model`, if it is one this kernel computes and its weights and bias
    /// are constants: f32, one group, NCHW or CHW, either 3x3 of stride 1
    /// padded by its dilation (the image's size kept), or strided, not
    /// dilated and of at most `PATCHES_CHANNELS` (4) input channels (by its
    /// windows, [`Patches`]).
    pub fn replacing_conv(
        model: &TypedModel,
        node: &TypedNode,
        conv: &Conv,
        isa: Isa,
    ) -> Option<DirectConv> {
        let input = model.outlet_fact(*node.inputs.first()?).ok()?;
        let spec = &conv.pool_spec;
        let batched = match spec.data_format {
            DataFormat::NCHW => true,
            DataFormat::CHW => false,
            _ => return None,
        };
        let plain = conv.q_params.is_none()
            && conv.group == 1
            && conv.kernel_fmt == KernelFormat::OIHW
            && input.datum_type == f32::datum_type()
            && node.inputs.len() == 3;
        let shape = input.shape.as_concrete()?;
        let image = spec.data_format.shape(shape).ok()?;
        let (weight_shape, weights) = constant_input::<f32>(model, node, 1)?;
        let (_, bias) = constant_input::<f32>(model, node, 2)?;
        let &[channels_out, channels_in, kh, kw] = weight_shape.as_slice() else {
            return None;
        };
        if !plain || channels_in != *image.c() {
            return None;
        }
        let padding = spec.computed_padding(image.hw_dims());
        let dilation = spec.dilation(0);
        let keeps_size = padding
            .iter()
            .all(|d| d.pad_before == dilation && d.pad_after == dilation);
        let [height, width] = image.hw_dims() else {
            return None;
        };
        if [kh, kw] == [3, 3]
            && spec.strides().iter().all(|&s| s == 1)
            && spec.dilations().iter().all(|&d| d == dilation)
            && keeps_size
        {
            DirectConv::new(
                3,
                dilation,
                &weights,
                &bias,
                (channels_out, channels_in),
                Layout::Images { batched },
                isa,
            )
            .ok()
        } else if spec.strides().iter().any(|&s| s > 1)
            && spec.dilations().iter().all(|&d| d == 1)
            && channels_in <= PATCHES_CHANNELS
        {
            let &[stride_y, stride_x] = spec.strides().as_ref() else {
                return None;
            };
            let [rows, columns] = [&padding[0], &padding[1]];
            let patches = Patches {
                batched,
                channels: channels_in,
                kernel: [kh, kw],
                stride: [stride_y, stride_x],
                before: [rows.pad_before, columns.pad_before],
                input: [*height, *width],
                output: [rows.convoluted, columns.convoluted],
            };
            (rows.convoluted * columns.convoluted >= NARROW).then_some(())?;
            DirectConv::new(
                1,
                0,
                &weights,
                &bias,
                (channels_out, channels_in * kh * kw),
                Layout::Patches(patches),
                isa,
            )
            .ok()
        } else {
            None
        }
    }

    /// The convolution of `input` (laid out as the op was made).
    pub fn run(&self, input: &Tensor) -> TractResult<Tensor> {
        self.run_on(&[input], tile_kernel(self.isa))
    }

    /// The convolution of `inputs`, one per piece of the input channels
    /// (a 1x1 convolution over their concatenation), each laid out as the
    /// op was made.
    pub fn run_pieces(&self, inputs: &[&Tensor]) -> TractResult<Tensor> {
        self.run_on(inputs, tile_kernel(self.isa))
    }

    /// The convolution with `kernel`'s tiles, the copies in and out
    /// compiled for the kernel's instructions too; in two halves on two
    /// threads inside [`on_two_threads`](super::on_two_threads)
    /// ([`Self::halves`]).
    fn run_on(&self, inputs: &[&Tensor], kernel: TileKernel) -> TractResult<Tensor> {
        let (inputs, added) = inputs.split_at(self.pieces.len().min(inputs.len()));
        ensure!(
            inputs.len() == self.pieces.len() && added.len() == usize::from(self.added.is_some()),
            "DirectConv: {} inputs, wanted {} (channels {:?})",
            inputs.len(),
            self.pieces.len(),
            self.pieces
        );
        let mut dimensions = None;
        for (input, &wanted) in inputs.iter().zip(&self.pieces) {
            let shape = input.shape();
            let (channels, height, width, output_shape) = self.dimensions(shape, wanted)?;
            ensure!(
                channels == wanted
                    && input.datum_type() == f32::datum_type()
                    && dimensions
                        .as_ref()
                        .is_none_or(|(h, w, _)| (*h, *w) == (height, width)),
                "DirectConv: input {:?} of {shape:?}, wanted f32 with {wanted} channels{}",
                input.datum_type(),
                if self.pieces.len() > 1 {
                    format!(" and the positions of the first of {:?}", inputs[0].shape())
                } else {
                    String::new()
                }
            );
            dimensions.get_or_insert((height, width, output_shape));
        }
        let (height, width, output_shape) = dimensions.context("DirectConv: no input")?;
        let channels = self.channels_in;
        let positions = height * width;
        let output_image = self.channels_out * positions / self.pooled.unwrap_or(1);
        if channels * positions == 0 || output_image == 0 {
            return Tensor::zero::<f32>(&output_shape);
        }
        // SAFETY: every value is written before it is read: the rows copied
        // out below write every value of every channel of every image.
        let mut output = unsafe { Tensor::uninitialized::<f32>(&output_shape)? };
        let views = inputs
            .iter()
            .map(|input| input.try_as_plain_ram())
            .collect::<TractResult<TVec<_>>>()?;
        let xs = views
            .iter()
            .map(|view| view.as_slice::<f32>())
            .collect::<TractResult<TVec<_>>>()?;
        // The added input's values, checked against the output's.
        let added = match (self.added, added.first()) {
            (Some(how), Some(input)) => {
                let wanted = match how {
                    Added::Same => output.len(),
                    Added::PerChannel => output.len() / (positions / self.pooled.unwrap_or(1)),
                };
                ensure!(
                    input.datum_type() == f32::datum_type() && input.len() == wanted,
                    "DirectConv: added input {:?} of {:?}, wanted f32 of {wanted} values ({how:?}) for \
                     an output of {output_shape:?}",
                    input.datum_type(),
                    input.shape()
                );
                Some((how, input.try_as_plain_ram()?))
            }
            _ => None,
        };
        let added = match &added {
            Some((how, values)) => Some((*how, values.as_slice::<f32>()?)),
            None => None,
        };
        let mut ys = output.try_as_plain_ram_mut()?;
        let ys = ys.as_slice_mut::<f32>()?;
        if matches!(self.layout, Layout::Channels { .. }) && positions < NARROW {
            // With an added input, the activation after the addition.
            let activation = if added.is_some() {
                Activation::None
            } else {
                self.activation
            };
            self.run_narrow(&xs, ys, positions, activation);
            if let Some((how, values)) = added {
                let images = ys.len() / output_image;
                let per_image = values.len() / images;
                for (ys, values) in ys
                    .chunks_exact_mut(output_image)
                    .zip(values.chunks_exact(per_image))
                {
                    self.add(ys, values, how, positions, 0..positions);
                }
            }
            return Ok(output);
        }
        let images = ys.len() / output_image;
        let whole = Part {
            xs: &xs,
            all_images: images,
            images: 0..images,
            ys,
            added,
            blocks: 0..self.channels_out.div_ceil(BLOCK),
            height,
            width,
            next: self.next_weights(),
        };
        if on_two() {
            self.convolve_in_halves(whole, kernel)?;
        } else {
            (kernel.convolve)(self, whole, kernel)?;
        }
        Ok(output)
    }

    /// `part` convolved in the [`halves`](Self::halves) it makes, two at
    /// once, or in turn.
    fn convolve_in_halves(&self, part: Part<'_>, kernel: TileKernel) -> TractResult<()> {
        match self.halves(part) {
            Halves::Two(a, b) => at_once(
                || (kernel.convolve)(self, a, kernel),
                || (kernel.convolve)(self, b, kernel),
            ),
            Halves::One(whole) => (kernel.convolve)(self, whole, kernel),
            Halves::InTurn(first, last) => {
                self.convolve_in_halves(first, kernel)?;
                self.convolve_in_halves(last, kernel)
            }
        }
    }

    /// The tiles path of a [`Part`]: its images' spans (1x1) or bands
    /// (3x3), the planes filled, the tiles of its blocks summed, the sums
    /// copied out (and the added input added), the buffers the thread's.
    #[inline(always)]
    fn run_part(&self, part: Part<'_>, kernel: TileKernel) -> TractResult<()> {
        let Part {
            xs,
            all_images,
            images: image_range,
            ys,
            added,
            blocks: block_range,
            height,
            width,
            next,
        } = part;
        let images = image_range.len();
        let positions = height * width;
        let first_block = block_range.start;
        let blocks = block_range.len();
        let channels = self.channels_out.min(block_range.end * BLOCK) - first_block * BLOCK;
        let output_image = channels * positions / self.pooled.unwrap_or(1);
        if images == 0 || output_image == 0 {
            return Ok(());
        }
        // A 1x1 convolution's positions by spans, each its own row; a 3x3
        // one's by bands of whole tiles of the image's: either's planes
        // and sums stay in the core's cache (the band as for every block,
        // whichever the part's, so every part's sums are the same).
        let all_blocks = self.channels_out.div_ceil(BLOCK);
        let mut image = Geometry::new(height, width, self.side, self.dilation, kernel.tile);
        let (span, extent) = if self.side == 1 {
            (SPAN.min(positions), positions)
        } else {
            let per_tile = kernel.tile * (self.channels_in + all_blocks * BLOCK) * size_of::<f32>();
            let tiles = (self.band / per_tile).max(1);
            // By phases where each is a vector of the tile's and the
            // image is one band.
            let d = self.dilation;
            if d == PHASED && d * d == kernel.lanes && height % d == 0 && width % d == 0 {
                let phases = Geometry::phases(height, width, kernel.tile);
                if tiles * kernel.tile >= phases.positions {
                    image = phases;
                }
            }
            ((tiles * kernel.tile).min(image.positions), image.positions)
        };
        let geometry = |from: usize, len: usize| {
            if self.side == 1 {
                Geometry::new(1, len, 1, 0, kernel.tile)
            } else {
                image.band(from, len)
            }
        };
        let full = geometry(0, span);
        // A 1x1 convolution's input channels are its planes when they are
        // first (the tiles' lanes past the span's end masked).
        let in_place = matches!(
            self.layout,
            Layout::Channels {
                input_channels_last: false,
                ..
            }
        );
        let per_channel = full.taps * BLOCK;
        let per_block = self.channels_in * per_channel;
        // The next convolution's weights, a share before each tile.
        let tiles = images
            * extent.div_ceil(span)
            * span.div_ceil(kernel.tile)
            * self.pieces.iter().map(|p| p.div_ceil(CHUNK)).sum::<usize>()
            * blocks;
        let mut prefetch = Prefetch::new(next, tiles);
        // The buffers are taken out of the thread's for the run, not used
        // in a closure handed to it: such a closure is compiled once, for
        // the baseline CPU (SSE2), where this body is compiled with each
        // tile's instructions (the copy out's activation and max among
        // them).
        let (mut planes, mut sums) = SCRATCH.take();
        {
            // Planes only where the input is copied into them, a piece's
            // at a time.
            let largest = self.pieces.iter().max().copied().unwrap_or(0);
            let planes = grown(&mut planes, if in_place { 0 } else { largest * full.plane });
            let sums = grown(&mut sums, blocks * BLOCK * full.positions);
            for (image, ys) in ys.chunks_exact_mut(output_image).enumerate() {
                for start in (0..extent).step_by(span) {
                    let len = span.min(extent - start);
                    let band = geometry(start, len);
                    let read;
                    let geometry = &band;
                    let sums = &mut sums[..blocks * BLOCK * geometry.positions];
                    let plane_of = if in_place {
                        read = Geometry {
                            plane: positions,
                            ..*geometry
                        };
                        &read
                    } else {
                        geometry
                    };
                    // Piece by piece, its planes (its channels of this image
                    // read in place, or copied into the planes), then by
                    // chunks of its channels each tile's positions for every
                    // block in turn: the chunk's planes around the tile and
                    // its weights stay in cache.
                    let mut offset = 0;
                    for (xs, &piece) in xs.iter().zip(&self.pieces) {
                        let per_image = xs.len() / all_images;
                        let xs = &xs[(image_range.start + image) * per_image..][..per_image];
                        let planes = if in_place {
                            &xs[start..]
                        } else {
                            let planes = &mut planes[..piece * geometry.plane];
                            if let Layout::Patches(patches) = &self.layout {
                                patches.fill(planes, geometry.plane, xs, start, len);
                            } else if self.input_channels_last() {
                                geometry.fill_transposed(
                                    planes,
                                    &xs[start * piece..][..len * piece],
                                    piece,
                                    self.isa,
                                );
                            } else {
                                // A 1x1 span's pixels, or the 3x3 band's image.
                                let (from, len) = if self.side == 1 {
                                    (start, len)
                                } else {
                                    (0, positions)
                                };
                                for (c, plane) in
                                    planes.chunks_exact_mut(geometry.plane).enumerate()
                                {
                                    geometry.fill(plane, &xs[c * positions + from..][..len]);
                                }
                            }
                            &*planes
                        };
                        for first in (0..piece).step_by(CHUNK) {
                            let chunk = &planes[first * plane_of.plane..];
                            let last = offset + (first + CHUNK).min(piece);
                            let first = offset + first;
                            for at in (0..geometry.positions).step_by(kernel.tile) {
                                let columns = geometry.columns(at, kernel.tile);
                                let rows = if columns == [u64::MAX; 3] {
                                    columns
                                } else {
                                    geometry.rows(at, kernel.tile)
                                };
                                let taps = geometry.taps_of(at, kernel.tile);
                                for (block, sums) in sums
                                    .chunks_exact_mut(BLOCK * geometry.positions)
                                    .enumerate()
                                {
                                    prefetch.step();
                                    let block = first_block + block;
                                    let weights = block * per_block;
                                    (kernel.run)(&Tile {
                                        weights: &self.weights[weights + first * per_channel
                                            ..weights + last * per_channel],
                                        bias: (first == 0).then(|| {
                                            &self.bias[block * BLOCK..(block + 1) * BLOCK]
                                        }),
                                        planes: chunk,
                                        geometry: plane_of,
                                        start: at,
                                        columns,
                                        rows,
                                        taps: taps.clone(),
                                        sums: sums.as_mut_ptr(),
                                    });
                                }
                            }
                        }
                        offset += piece;
                    }
                    // The output's position of the geometry's first: a
                    // band's positions are the image's.
                    let out = Span {
                        start: if self.side == 1 { start } else { 0 },
                        positions,
                    };
                    // One copy per activation, each its own loop; with
                    // an added input, the activation after the addition.
                    let out = Out {
                        ys: &mut *ys,
                        channels,
                        span: out,
                    };
                    match (self.activation, added.is_some()) {
                        (Activation::None, _) | (_, true) => {
                            self.copy_out(out, sums, geometry, kernel, |sum| {
                                Activation::None.apply(sum)
                            })
                        }
                        (Activation::Relu, false) => {
                            self.copy_out(out, sums, geometry, kernel, |sum| {
                                Activation::Relu.apply(sum)
                            })
                        }
                        (Activation::PRelu { slope }, false) => {
                            self.copy_out(out, sums, geometry, kernel, |sum| {
                                Activation::PRelu { slope }.apply(sum)
                            })
                        }
                    }
                    // The span's outputs (a 3x3 image's once, after its
                    // last band) plus the added input, activated.
                    if let Some((how, values)) = added {
                        if self.side == 1 || start + len >= extent {
                            let span = if self.side == 1 {
                                start..start + len
                            } else {
                                0..positions
                            };
                            let per_image = values.len() / images;
                            let values = &values[image * per_image..][..per_image];
                            self.add(ys, values, how, positions, span);
                        }
                    }
                }
            }
        }
        SCRATCH.set((planes, sums));
        Ok(())
    }

    /// `whole` in two halves of about the same work, for two threads:
    /// its images in two, or one image's blocks of output channels in
    /// two where its output's channels come first; an odd batch's images
    /// but the last, then the last, where that one's blocks split; itself
    /// where it is too little work ([`SPLIT_IMAGES_WORK`],
    /// [`SPLIT_BLOCKS_WORK`] multiply-adds) or one image of one block.
    fn halves<'a>(&self, whole: Part<'a>) -> Halves<'a> {
        let taps = self.side * self.side;
        let positions = whole.height * whole.width;
        let per_image = positions * self.channels_in * taps * self.channels_out;
        let work = whole.images.len() * per_image;
        let channels_first = !matches!(
            self.layout,
            Layout::Channels {
                output_channels_last: true,
                ..
            }
        );
        let blocks_split =
            whole.blocks.len() > 1 && channels_first && per_image >= SPLIT_BLOCKS_WORK;
        if work < SPLIT_IMAGES_WORK {
            return Halves::One(whole);
        }
        let (images, blocks) = (whole.images.clone(), whole.blocks.clone());
        let count = images.len();
        if count > 1 {
            let in_turn = count % 2 == 1 && blocks_split;
            let first = if in_turn {
                count - 1
            } else {
                count.div_ceil(2)
            };
            let middle = images.start + first;
            let ys_at = whole.ys.len() / count * first;
            let (a, b) = split(
                whole,
                [images.start..middle, middle..images.end],
                [blocks.clone(), blocks],
                ys_at,
                |_, len| len / count * first,
            );
            return if in_turn {
                Halves::InTurn(a, b)
            } else {
                Halves::Two(a, b)
            };
        }
        if !blocks_split {
            return Halves::One(whole);
        }
        // One image, its output channels first: the first half's
        // channels, then the second's.
        let middle = blocks.start + blocks.len().div_ceil(2);
        let channels = (middle - blocks.start) * BLOCK;
        let per_channel = positions / self.pooled.unwrap_or(1);
        let (a, b) = split(
            whole,
            [images.clone(), images],
            [blocks.start..middle, middle..blocks.end],
            channels * per_channel,
            |how, _| match how {
                Added::Same => channels * per_channel,
                Added::PerChannel => channels,
            },
        );
        Halves::Two(a, b)
    }

    /// The output `ys` of one image (`positions` per channel, its
    /// channels first) at the positions `span` of every channel, plus the
    /// added `values` there (or the channel's one value), through the
    /// activation: tract's `Add` then the activation's operators.
    #[inline(always)]
    fn add(
        &self,
        ys: &mut [f32],
        values: &[f32],
        how: Added,
        positions: usize,
        span: Range<usize>,
    ) {
        let added = (values, how, positions, span);
        match self.activation {
            Activation::None => add_each(ys, added, |sum| sum),
            Activation::Relu => add_each(ys, added, |sum| Activation::Relu.apply(sum)),
            Activation::PRelu { slope } => {
                add_each(ys, added, |sum| Activation::PRelu { slope }.apply(sum))
            }
        }
    }

    /// The next convolution's weights to prefetch (none after the last).
    fn next_weights(&self) -> &[f32] {
        self.next.as_deref().map_or(&[], |w| w)
    }

    /// A 1x1 convolution of fewer `positions` than [`NARROW`] (the
    /// estimators' heads, one position; the pyramid pooling's smaller
    /// priors): per image, position and block of output channels, eight
    /// sums from the bias over the input channels, the packed weights one
    /// vector per channel, written through `activation`.
    fn run_narrow(&self, xs: &[&[f32]], ys: &mut [f32], positions: usize, activation: Activation) {
        let (channels_in, channels_out) = (self.channels_in, self.channels_out);
        let images = ys.len() / (channels_out * positions).max(1);
        let (input_last, output_last) = match self.layout {
            Layout::Channels {
                input_channels_last,
                output_channels_last,
                ..
            } => (input_channels_last, output_channels_last),
            Layout::Images { .. } | Layout::Patches(_) => (false, false),
        };
        let blocks = self.channels_out.div_ceil(BLOCK);
        let mut prefetch = Prefetch::new(self.next_weights(), images * positions * blocks);
        for (image, ys) in ys.chunks_exact_mut(channels_out * positions).enumerate() {
            for p in 0..positions {
                for (block, weights) in self.weights.chunks_exact(channels_in * BLOCK).enumerate() {
                    prefetch.step();
                    let mut sums = [0.0; BLOCK];
                    sums.copy_from_slice(&self.bias[block * BLOCK..(block + 1) * BLOCK]);
                    let mut weights = weights.chunks_exact(BLOCK);
                    for (xs, &piece) in xs.iter().zip(&self.pieces) {
                        let xs = &xs[image * piece * positions..][..piece * positions];
                        for (i, weights) in weights.by_ref().take(piece).enumerate() {
                            let x = xs[if input_last {
                                p * piece + i
                            } else {
                                i * positions + p
                            }];
                            for (sum, w) in sums.iter_mut().zip(weights) {
                                *sum += w * x;
                            }
                        }
                    }
                    for (lane, sum) in sums.iter().enumerate() {
                        let o = block * BLOCK + lane;
                        if o < channels_out {
                            ys[if output_last {
                                p * channels_out + o
                            } else {
                                o * positions + p
                            }] = activation.apply(*sum);
                        }
                    }
                }
            }
        }
    }

    /// Whether the input is positions of contiguous channels.
    fn input_channels_last(&self) -> bool {
        matches!(
            self.layout,
            Layout::Channels {
                input_channels_last: true,
                ..
            }
        )
    }

    /// Copies the `sums` of one span of an image (`BLOCK` rows of
    /// `geometry.positions` per block) through `activation` into the
    /// image's output `ys`: by channel, each row's sums to the span's
    /// end; where the output's channels are last, the sums activated in
    /// place, then transposed; a max over runs taken in, by the tile
    /// `kernel`'s [`TileKernel::max_runs`] where it takes them.
    #[inline(always)]
    fn copy_out(
        &self,
        out: Out<'_>,
        sums: &mut [f32],
        geometry: &Geometry,
        kernel: TileKernel,
        activation: impl Fn(f32) -> f32,
    ) {
        let Out {
            ys,
            channels,
            span: Span { start, positions },
        } = out;
        // A 1x1 convolution's span is its geometry's one row.
        let len = geometry.width;
        if let Layout::Channels {
            output_channels_last: true,
            ..
        } = self.layout
        {
            for sums in sums.chunks_exact_mut(geometry.positions).take(channels) {
                for sum in &mut sums[..len] {
                    *sum = activation(*sum);
                }
            }
            let ys = &mut ys[start * channels..(start + len) * channels];
            transpose(
                sums,
                geometry.positions,
                ys,
                channels,
                (channels, len),
                self.isa,
            );
            return;
        }
        if let Some(k) = self.pooled {
            // Spans start at whole runs of k (`max_after`); the max as
            // tract's pool takes it: from f32::MIN, a value replaces the
            // running maximum only when greater.
            let runs = positions / k;
            let ys = &mut ys[start / k..];
            let span = Runs {
                sums,
                row: geometry.positions,
                len,
                k,
                channels,
            };
            if !(kernel.max_runs)(span, ys, runs, self.activation) {
                let Runs {
                    sums,
                    row,
                    len,
                    k,
                    channels,
                } = span;
                for (o, sums) in sums.chunks_exact(row).take(channels).enumerate() {
                    let ys = &mut ys[o * runs..][..len / k];
                    for (y, run) in ys.iter_mut().zip(sums[..len].chunks_exact(k)) {
                        *y = max_of(run, &activation);
                    }
                }
            }
            return;
        }
        if geometry.phases > 1 {
            // Each pixel row's runs of d from its phase row of each
            // position (`Geometry::fill_phases`).
            const D: usize = PHASED;
            let across = geometry.width;
            for (o, sums) in sums
                .chunks_exact(geometry.positions)
                .take(channels)
                .enumerate()
            {
                let ys = &mut ys[o * positions + start..][..positions];
                let (sums, _) = sums.as_chunks::<D>();
                for (y, line) in ys.chunks_exact_mut(across * D).enumerate() {
                    let (line, _) = line.as_chunks_mut::<D>();
                    let sums = sums[y / D * across * D + y % D..].iter().step_by(D);
                    for (run, sums) in line.iter_mut().zip(sums) {
                        *run = sums.map(&activation);
                    }
                }
            }
            return;
        }
        // The image's positions the sums are of, to the image's end (a
        // band's last tile reaches past it).
        let (row, width, from) = (geometry.row, geometry.width, geometry.from);
        let end = (from + geometry.positions).min(geometry.height * row);
        for (o, sums) in sums
            .chunks_exact(geometry.positions)
            .take(channels)
            .enumerate()
        {
            let ys = &mut ys[o * positions + start..];
            if row == width {
                // One run: a 1x1 convolution's span, or unpadded rows.
                for (y, &sum) in ys[from..end].iter_mut().zip(sums) {
                    *y = activation(sum);
                }
                continue;
            }
            // Each row's run, its padding dropped.
            let mut at = from;
            while at < end {
                let (y, x) = (at / row, at % row);
                let n = (row - x).min(end - at);
                let inside = width.saturating_sub(x).min(n);
                let ys = &mut ys[y * width + x..][..inside];
                for (y, &sum) in ys.iter_mut().zip(&sums[at - from..]) {
                    *y = activation(sum);
                }
                at += n;
            }
        }
    }

    /// Channels, height and width of the images in an input of `shape`
    /// (a 1x1 convolution's channels as one row each), and the output's
    /// shape.
    fn dimensions(
        &self,
        shape: &[usize],
        channels: usize,
    ) -> TractResult<(usize, usize, usize, TVec<usize>)> {
        match (&self.layout, shape) {
            (Layout::Images { batched: true }, &[n, c, h, w]) => {
                Ok((c, h, w, tvec![n, self.channels_out, h, w]))
            }
            (Layout::Images { batched: false }, &[c, h, w]) => {
                Ok((c, h, w, tvec![self.channels_out, h, w]))
            }
            (
                Layout::Channels {
                    images,
                    output_shape,
                    ..
                },
                _,
            ) => {
                let values: usize = shape.iter().product();
                let positions = values / (channels * images).max(1);
                let out: usize = output_shape.iter().product();
                let pooled = positions / self.pooled.unwrap_or(1);
                ensure!(
                    positions * channels * images == values
                        && pooled * self.pooled.unwrap_or(1) == positions
                        && images * pooled * self.channels_out == out,
                    "DirectConv: input of shape {shape:?} for {} channels to {output_shape:?}",
                    channels
                );
                Ok((channels, 1, positions, output_shape.clone()))
            }
            (Layout::Patches(patches), _) => {
                let [kh, kw] = patches.kernel;
                let [rows, columns] = patches.output;
                let (output_shape, c) = match (patches.batched, shape) {
                    (true, &[n, c, h, w]) if [c, h, w] == patches.image() => {
                        (tvec![n, self.channels_out, rows, columns], c)
                    }
                    (false, &[c, h, w]) if [c, h, w] == patches.image() => {
                        (tvec![self.channels_out, rows, columns], c)
                    }
                    _ => bail!(
                        "DirectConv: input of shape {shape:?}, wanted {} of {:?}",
                        if patches.batched { "NCHW" } else { "CHW" },
                        patches.image()
                    ),
                };
                Ok((c * kh * kw, 1, rows * columns, output_shape))
            }
            (Layout::Images { batched }, _) => bail!(
                "DirectConv: input of shape {shape:?}, wanted {} with {} channels",
                if *batched { "NCHW" } else { "CHW" },
                channels
            ),
        }
    }
}

/// The first `len` values of `buffer`, grown to hold them.
fn grown(buffer: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buffer.len() < len {
        buffer.resize(len, 0.0);
    }
    &mut buffer[..len]
}

impl Op for DirectConv {
    fn name(&self) -> StaticName {
        "DirectConv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let layout = match &self.layout {
            Layout::Images { .. } => String::new(),
            Layout::Patches(patches) => format!(
                ", windows of {:?}, stride {:?}, {:?} to {:?}",
                patches.kernel, patches.stride, patches.input, patches.output
            ),
            Layout::Channels {
                images,
                input_channels_last,
                output_channels_last,
                ..
            } => format!(
                ", {images} x channels {} to {}",
                if *input_channels_last {
                    "last"
                } else {
                    "first"
                },
                if *output_channels_last {
                    "last"
                } else {
                    "first"
                }
            ),
        };
        let pieces = if self.pieces.len() > 1 {
            format!(", inputs of {:?}", self.pieces)
        } else {
            String::new()
        };
        let pooled = self
            .pooled
            .map(|k| format!(", max over runs of {k}"))
            .unwrap_or_default();
        let added = match self.added {
            Some(Added::Same) => ", plus an input",
            Some(Added::PerChannel) => ", plus a value per channel",
            None => "",
        };
        Ok(vec![format!(
            "{side}x{side}, {} to {} channels, dilation {}{layout}{pieces}{pooled}{added}",
            self.channels_in,
            self.channels_out,
            self.dilation,
            side = self.side
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for DirectConv {
    tract_onnx::tract_core::op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let inputs: TVec<&Tensor> = inputs.iter().map(|input| &**input).collect();
        Ok(tvec!(self.run_pieces(&inputs)?.into_tvalue()))
    }
}

impl TypedOp for DirectConv {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let input = inputs.first().context("DirectConv: no input")?;
        let shape = match &self.layout {
            Layout::Images { .. } => {
                let mut shape = input.shape.clone();
                let channel_axis = shape
                    .len()
                    .checked_sub(3)
                    .context("DirectConv: input rank < 3")?;
                shape.set(channel_axis, self.channels_out.to_dim());
                shape
            }
            Layout::Channels { output_shape, .. } => output_shape.iter().collect(),
            Layout::Patches(patches) => {
                let [rows, columns] = patches.output;
                let mut shape: TVec<TDim> = tvec![];
                if patches.batched {
                    shape.push(
                        input
                            .shape
                            .first()
                            .context("DirectConv: input rank 0")?
                            .clone(),
                    );
                }
                shape.extend([self.channels_out, rows, columns].map(|d| d.to_dim()));
                shape.into()
            }
        };
        Ok(tvec!(f32::fact(shape)))
    }

    as_op!();
}
