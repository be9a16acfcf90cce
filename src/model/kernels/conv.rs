//! f32 convolutions of stride 1, 3x3 that keep the image's size and 1x1,
//! and the strided ones of an image's few channels, computed directly on
//! x86 instead of as tract's matrix products: [`DirectConv`].
//!
//! tract 0.23 runs every 3x3 convolution of the RGB extractor but the
//! strided ones (the ResNet blocks, the dilated ones, the upsampling
//! blocks) as a product of the weights with patches it gathers panel by
//! panel (its lazy im2col): 3.1 ms for the edge graph's largest (32 to 32
//! channels at 96 x 96), where ONNX Runtime's direct convolution takes
//! 1.2. Here each input channel is copied once into a plane of its rows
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
//! is neither read nor summed (layer3's 12 x 12 with dilation 2: 96 to
//! 96 channels 189 → 165 µs, with its rows filled as one run). With
//! dilation 4 and AVX-512's 16 lanes the image goes by its phases
//! ([`Geometry::phases`]): the 16 images of every fourth pixel, side by
//! side, each position's 16 phases one vector, so that a tap reads the
//! image for a whole vector or not at all, and only the taps inside the
//! image are summed (layer4's 12 x 12: 49 vectors' taps of 63; `cargo
//! bench --bench kernels -- direct_conv`, 128 to 128 channels: 256 → 200
//! µs, its runs of four pixels copied in and out as arrays).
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
//! input, then activated (left to tract, an `Add` and `Max` of their
//! own: 13 nodes, 0.13 ms of the edge graph).
//!
//! A strided convolution of few input channels (the ResNet stem's 7x7,
//! stride 2, on the RGB crop) is a 1x1 convolution of its windows
//! ([`Patches`]): per span of output positions, each window offset of
//! each channel is one plane, copied from the rows' phases (every second
//! pixel, for stride 2), and the 1x1 tiles sum them. tract gathers those
//! windows panel by panel for its product, after a pass that pads the
//! image: 396 µs for the edge graph's stem, here 237 (ONNX Runtime: 163).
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
/// by tiles (masked past the positions). Per-node timings of the pyramid
/// pooling's 128 to 128 channels: per position 8, 13, 20 and 60 µs for 1,
/// 4, 9 and 36 positions, by tiles 23 to 26 µs for 4 to 36.
const NARROW: usize = 16;

/// Most input channels of a strided convolution computed by its windows
/// ([`Patches`]): an image's (the ResNet stem's 7x7, stride 2, on RGB:
/// 237 µs against tract's 396 with its padding). With more channels
/// tract's own product is as fast (the first strided 3x3 of the ResNet,
/// 32 to 64 channels at 24 x 24: 76 against 71 µs).
const PATCHES_CHANNELS: usize = 4;

/// Bytes of a 3x3 convolution's planes and sums per band of its
/// positions, a quarter of this core's L2: the edge graph's largest (32
/// to 32 channels at 96 x 96, 2.4 MB of planes and sums) in five bands,
/// 1.35 → 1.24 ms (`cargo bench --bench kernels -- direct_conv`; the
/// paper graph's 64 to 64 at 192 x 192: 29.2 → 21.8 ms); bands of 256 KB
/// to 1 MB alike.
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
    fn apply(self, sum: f32) -> f32 {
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

/// The windows of a convolution of any kernel, stride and padding (the
/// ResNet stem's 7x7, stride 2, padding 3) on images of one size, as the
/// input channels (input channel, ky, kx: the OIHW weights' order) of a
/// 1x1 convolution over the output positions: each span's are written
/// into the planes (zero where a window reaches into the padding), and
/// the 1x1 tiles sum them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Patches {
    batched: bool,
    channels: usize,
    kernel: [usize; 2],
    stride: [usize; 2],
    /// Rows above and columns left of the image in the windows of output
    /// (0, 0).
    before: [usize; 2],
    /// Input height and width.
    input: [usize; 2],
    /// Output height and width.
    output: [usize; 2],
}

impl Patches {
    /// Channels, height and width of the images.
    fn image(&self) -> [usize; 3] {
        [self.channels, self.input[0], self.input[1]]
    }

    /// Writes the `planes` (one per window offset of each channel, the
    /// positions `start..start + len` of the output) from one image's
    /// `pixels`. What follows the positions in each plane is left as it
    /// was, as for [`Geometry::fill_transposed`].
    ///
    /// Output column x reads, at window column kx, column x·s + kx of
    /// the row padded by `before` zeros: value x + kx / s of the padded
    /// row's phase kx mod s (its every s-th value from kx mod s). With
    /// the phases of the rows the span reads written once (`phases`, by
    /// channel, row and phase), each plane's run of an output row is one
    /// copy.
    fn fill(&self, planes: &mut [f32], plane: usize, pixels: &[f32], start: usize, len: usize) {
        let [height, width] = self.input;
        let [kh, kw] = self.kernel;
        let [sy, sx] = self.stride;
        let columns = self.output[1];
        // Values per phase an output row reads.
        let reach = columns + (kw - 1) / sx;
        let (first_row, last_row) = (start / columns, (start + len - 1) / columns);
        // Input rows of the span's windows, padding included.
        let (top, bottom) = (first_row * sy, last_row * sy + kh);
        let rows = bottom - top;
        PHASES.with_borrow_mut(|phases| {
            let phases = grown(phases, self.channels * rows * sx * reach);
            for (c, phases) in phases.chunks_exact_mut(rows * sx * reach).enumerate() {
                for (r, phases) in phases.chunks_exact_mut(sx * reach).enumerate() {
                    let y = (top + r)
                        .checked_sub(self.before[0])
                        .filter(|&y| y < height);
                    let Some(y) = y else {
                        phases.fill(0.0);
                        continue;
                    };
                    let line = &pixels[(c * height + y) * width..][..width];
                    for (phase, values) in phases.chunks_exact_mut(reach).enumerate() {
                        // Padded column j·s + phase is pixel j·s + phase - before.
                        let inside = strided::inside(sx, self.before[1], width, phase, reach);
                        values[..inside.start].fill(0.0);
                        values[inside.end..].fill(0.0);
                        let first = (inside.start * sx + phase).saturating_sub(self.before[1]);
                        strided::each(&mut values[inside], &line[first..], sx, |value, pixel| {
                            *value = pixel;
                        });
                    }
                }
            }
            for (row, plane) in planes.chunks_exact_mut(plane).enumerate() {
                let (c, ky, kx) = (row / (kh * kw), row / kw % kh, row % kw);
                let (phase, shift) = (kx % sx, kx / sx);
                // The span's runs of output rows, from its first position.
                let (mut q, mut y, mut x) = (0, first_row, start % columns);
                while q < len {
                    let n = (columns - x).min(len - q);
                    let line = ((c * rows + y * sy + ky - top) * sx + phase) * reach;
                    copy_short(&mut plane[q..q + n], &phases[line + x + shift..][..n]);
                    (q, y, x) = (q + n, y + 1, 0);
                }
            }
        });
    }
}

/// Where one pass of the tiles goes in the output: the output position
/// of its geometry's first (a 1x1 span's start; 0 for a band, whose
/// positions are the image's), in an image of `positions` per channel.
#[derive(Clone, Copy)]
struct Span {
    start: usize,
    positions: usize,
}

/// Where a tile reads and writes, for images of one size.
#[derive(Clone, Copy)]
struct Geometry {
    width: usize,
    /// Row length in the planes and in the sums: the width, or the width
    /// and `dilation` zeros of padding (see [`Geometry::new`]).
    row: usize,
    dilation: usize,
    /// Positions computed per output channel: height · row, rounded up
    /// to whole tiles.
    positions: usize,
    /// Length of one input channel's plane.
    plane: usize,
    /// Offset of each tap from the position it sums into (the first
    /// `taps`), by rows of taps ([`row_of`], [`column_of`]).
    offsets: [usize; MAX_TAPS],
    taps: usize,
    height: usize,
    /// The image's position of this geometry's first: 0 but in a band
    /// ([`Geometry::band`]); `positions` and `plane` are the band's, the
    /// rest the image's.
    from: usize,
    /// The image's dilation d where its positions are its phases
    /// ([`Geometry::phases`]): each position of the geometry, `width` by
    /// `height` and dilation 1, is `d·d` values of the planes and sums,
    /// one per phase. 1 for the image's own positions.
    phases: usize,
}

/// Most positions per tile: a tile's masks are bits of a `u64`.
const MAX_TILE: usize = 64;

impl Geometry {
    /// The rows are padded (the d zeros after a row its right padding and
    /// the next row's left, no masks) unless that computes more than 1/8
    /// more positions than rows of the width alone with masked taps: the
    /// masked loads cost about that much more (the 3x3 bench at 96 x 96,
    /// 1.46 against 1.30 ms), the padding a quarter of the positions at
    /// 12 x 12 and 1 % at 96 x 96.
    fn new(height: usize, width: usize, side: usize, dilation: usize, tile: usize) -> Geometry {
        debug_assert!(tile <= MAX_TILE);
        let whole = |row: usize| (height * row).div_ceil(tile) * tile;
        let row = if whole(width + dilation) * 8 > whole(width) * 9 {
            width
        } else {
            width + dilation
        };
        let positions = whole(row);
        let taps = side * side;
        let mut offsets = [0; MAX_TAPS];
        for (t, offset) in offsets.iter_mut().enumerate().take(taps) {
            *offset = (row_of(t, taps) * row + column_of(t, taps)) * dilation;
        }
        Geometry {
            width,
            row,
            dilation,
            positions,
            plane: positions + offsets[taps - 1],
            offsets,
            taps,
            height,
            from: 0,
            phases: 1,
        }
    }

    /// A 3x3 convolution of dilation d = [`PHASED`] on an image of
    /// `height` x `width`, multiples of d, by its phases: the d·d images
    /// of every d-th pixel from (a, b), each one dilated by 1, side by
    /// side. The planes and sums hold, for each position (Y, X) of a
    /// phase, its d·d phases' values (pixel (d·Y + a, d·X + b) at a·d +
    /// b), so every tap reads the same phase, one position of phases
    /// away: with d·d the tile's lanes (AVX-512's 16), a vector is one
    /// position of phases, and a tap left or right of the centre reads
    /// the image for all of its lanes or for none. The tiles skip those
    /// vectors, so the taps summed are those inside the image: at 12 x
    /// 12 with dilation 4, 49 vectors' taps, against 63 with the image's
    /// own positions and their masks.
    fn phases(height: usize, width: usize, tile: usize) -> Geometry {
        let (d, lanes) = (PHASED, PHASED * PHASED);
        let (height, width) = (height / d, width / d);
        let positions = (height * width * lanes).div_ceil(tile) * tile;
        let mut offsets = [0; MAX_TAPS];
        for (t, offset) in offsets.iter_mut().enumerate() {
            *offset = (row_of(t, MAX_TAPS) * width + column_of(t, MAX_TAPS)) * lanes;
        }
        Geometry {
            width,
            row: width,
            dilation: 1,
            positions,
            plane: positions + offsets[MAX_TAPS - 1],
            offsets,
            taps: MAX_TAPS,
            height,
            from: 0,
            phases: d,
        }
    }

    /// The band of `len` of this image's positions from `from`, a
    /// multiple of the tile: its planes are their window of the image's
    /// ([`Geometry::fill`]), its sums those positions'.
    fn band(&self, from: usize, len: usize) -> Geometry {
        Geometry {
            positions: len,
            plane: len + self.offsets[self.taps - 1],
            from,
            ..*self
        }
    }

    /// For the `tile` positions from `start`, which read a pixel of their
    /// row through a tap of each column (kx = 0, 1, 2): bit p of mask kx
    /// is set where position start + p does, clear where that tap falls
    /// in the padding left or right of the image (and would read the
    /// neighbouring row's pixel).
    ///
    /// A 1x1 convolution's positions are one row (`width` of them): its
    /// masks are all set (`u64::MAX`) where the whole tile lies in the
    /// row, set below the row's end where the tile reaches past it.
    /// Padded rows need no masks: all set.
    fn columns(&self, start: usize, tile: usize) -> [u64; 3] {
        if self.row > self.width {
            return [u64::MAX; 3];
        }
        if self.taps == 1 {
            let inside = self.width.saturating_sub(start);
            return [if inside >= tile {
                u64::MAX
            } else {
                (1 << inside) - 1
            }; 3];
        }
        let (width, d, lanes) = (self.width, self.dilation, self.phases * self.phases);
        let mut masks = [0u64; 3];
        for p in 0..tile {
            let x = (self.from + start + p) / lanes % width;
            for (kx, mask) in masks.iter_mut().enumerate() {
                // Column x + (kx - 1)·d inside [0, width).
                if x + kx * d >= d && x + kx * d < width + d {
                    *mask |= 1 << p;
                }
            }
        }
        masks
    }

    /// For the `tile` positions from `start`, which read a row of the
    /// image through a tap of each row (ky = 0, 1, 2): bit p of mask ky
    /// is set where position start + p does, clear where that tap falls
    /// in the zeros above or below the image. A 1x1 convolution's are
    /// all set.
    fn rows(&self, start: usize, tile: usize) -> [u64; 3] {
        if self.taps == 1 {
            return [u64::MAX; 3];
        }
        let (height, d, lanes) = (self.height, self.dilation, self.phases * self.phases);
        let mut masks = [0u64; 3];
        for p in 0..tile {
            let y = (self.from + start + p) / lanes / self.row;
            for (ky, mask) in masks.iter_mut().enumerate() {
                // Row y + (ky - 1)·d inside [0, height).
                if y + ky * d >= d && y + ky * d < height + d {
                    *mask |= 1 << p;
                }
            }
        }
        masks
    }

    /// For the `tile` positions from `start`, the taps that read a row
    /// of the image for any of them: the top row of taps reads only the
    /// zeros above the image for positions in the first `dilation` rows,
    /// the bottom row only those below for the last `dilation` rows, and
    /// a tile that lies in those rows skips them (at 12 x 12 with
    /// dilation 4, a tile of four rows in two of three). Positions past
    /// the image's (a tile's tail) need none. The rows of taps skipped
    /// are the first or the last, so the taps left are a range. (The
    /// sums are those with the zeros' products, but for weights that are
    /// not finite.)
    fn taps_of(&self, start: usize, tile: usize) -> Range<usize> {
        if self.taps == 1 {
            return 0..1;
        }
        let (start, lanes) = (self.from + start, self.phases * self.phases);
        let row = self.row * lanes;
        let first = start / row;
        let last = (start + tile).min(self.height * row).saturating_sub(1) / row;
        let top = if last >= self.dilation { 0 } else { MAX_SIDE };
        let bottom = if first + self.dilation < self.height {
            MAX_TAPS
        } else {
            MAX_TAPS - MAX_SIDE
        };
        top..bottom
    }

    /// Writes the `planes` of `channels` (one per channel, a 1x1
    /// convolution's positions) from `pixels`, each position's channels
    /// contiguous: their transpose. What follows the positions in each
    /// plane is left as it was: the sums there, up to the last whole
    /// tile, are not copied out.
    fn fill_transposed(&self, planes: &mut [f32], pixels: &[f32], channels: usize) {
        transpose(
            pixels,
            channels,
            planes,
            self.plane,
            pixels.len() / channels,
            channels,
        );
    }

    fn offsets(&self) -> &[usize] {
        &self.offsets[..self.taps]
    }

    /// Writes one channel's `plane`, from the image's `pixels` (its rows
    /// of `width`): the image's plane is those rows after `dilation` rows
    /// of zeros and `dilation` zeros more, each row followed by its
    /// padding (if any), zeros past the last; a band's, that plane's
    /// values from the band's first position.
    fn fill(&self, plane: &mut [f32], pixels: &[f32]) {
        if self.phases > 1 {
            self.fill_phases(plane, pixels);
            return;
        }
        let (row, width) = (self.row, self.width);
        // Where the image's first row starts in the image's plane, and
        // where the band's plane starts and ends there.
        let first = self.dilation * (row + 1);
        let (start, end) = (self.from, self.from + plane.len());
        let before = first.saturating_sub(start).min(plane.len());
        plane[..before].fill(0.0);
        let mut at = start.max(first);
        while at < end {
            let y = (at - first) / row;
            let x = (at - first) % row;
            if y >= self.height {
                plane[at - start..].fill(0.0);
                break;
            }
            // Unpadded rows are one run, to the image's end.
            let n = if row == width {
                (self.height * row - (at - first)).min(end - at)
            } else {
                (row - x).min(end - at)
            };
            let out = &mut plane[at - start..][..n];
            let inside = if row == width {
                n
            } else {
                width.saturating_sub(x).min(n)
            };
            copy_short(&mut out[..inside], &pixels[y * width + x..][..inside]);
            out[inside..].fill(0.0);
            at += n;
        }
    }
}

impl Geometry {
    /// [`fill`](Self::fill) by phases ([`Geometry::phases`]): one row of
    /// zero positions and one zero position before the image's, as for
    /// dilation 1, then each pixel row's runs of d pixels, each run one
    /// phase row of a position; zeros after.
    fn fill_phases(&self, plane: &mut [f32], pixels: &[f32]) {
        const D: usize = PHASED;
        let (width, image) = (self.width * D, self.height * self.width * D * D);
        let first = (self.row + 1) * D * D;
        plane[..first].fill(0.0);
        plane[first + image..].fill(0.0);
        // Each position's runs of D, one per pixel row of its phases.
        let (runs, _) = plane[first..first + image].as_chunks_mut::<D>();
        for (y, line) in pixels.chunks_exact(width).take(self.height * D).enumerate() {
            let (pixels, _) = line.as_chunks::<D>();
            let runs = runs[y / D * self.width * D + y % D..].iter_mut().step_by(D);
            for (run, pixels) in runs.zip(pixels) {
                *run = *pixels;
            }
        }
    }
}

/// One tile's kernel: the sums of `BLOCK` output channels (the block's
/// bias, or the sums already there, plus, over the planes' input channels
/// and every tap, weight times plane value, zero where the tap's column
/// mask is clear) at `tile` positions from `start`, into `sums` (`BLOCK`
/// rows of `positions`).
#[derive(Clone, Copy)]
struct TileKernel {
    tile: usize,
    /// Positions per vector of the tile.
    lanes: usize,
    run: fn(&Tile),
    /// [`DirectConv::run_part`] compiled for the tile's instructions.
    convolve: fn(&DirectConv, Part<'_>, TileKernel) -> TractResult<()>,
    /// The max over each run of activated sums ([`max_of`]) of every
    /// channel of the [`Runs`], into `ys` (a channel's from the one
    /// before's plus `out_row`): whether it took them (not where it takes
    /// no such run length: those by [`max_of`]).
    max_runs: fn(runs: Runs, ys: &mut [f32], out_row: usize, Activation) -> bool,
}

/// One span's sums for a max over runs: `channels` rows of `sums`, each
/// `row` after the one before, their first `len` by runs of `k`.
#[derive(Clone, Copy)]
struct Runs<'a> {
    sums: &'a [f32],
    row: usize,
    len: usize,
    k: usize,
    channels: usize,
}

/// A share of a [`DirectConv`]'s work, for one thread: the `images` of
/// each input piece's values `xs` (`all_images` in all) into `ys` (the
/// output of those images, or of one image the channels of `blocks`),
/// the added input's `added` values for the same outputs, `next` the
/// share of the next convolution's weights to prefetch.
pub(super) struct Part<'a> {
    xs: &'a [&'a [f32]],
    all_images: usize,
    images: Range<usize>,
    ys: &'a mut [f32],
    added: Option<(Added, &'a [f32])>,
    /// The blocks of output channels, of `BLOCK` each.
    blocks: Range<usize>,
    height: usize,
    width: usize,
    next: &'a [f32],
}

/// A [`Part`] in two halves, one per thread, or whole; or, for an odd
/// batch, its images but the last, then the last, each to be halved in
/// turn (five images as two and two, then the fifth's blocks halved,
/// where three and two would leave one thread idle a fifth of the time).
enum Halves<'a> {
    Two(Part<'a>, Part<'a>),
    One(Part<'a>),
    InTurn(Part<'a>, Part<'a>),
}

/// `part` in two at value `ys_at` of its output and `added_at(how,
/// values)` of its added input's values: the first with the first of
/// `images` and `blocks`, the second with the second, each half of the
/// next weights to prefetch.
fn split<'a>(
    part: Part<'a>,
    [images_a, images_b]: [Range<usize>; 2],
    [blocks_a, blocks_b]: [Range<usize>; 2],
    ys_at: usize,
    added_at: impl Fn(Added, usize) -> usize,
) -> (Part<'a>, Part<'a>) {
    let (ys_a, ys_b) = part.ys.split_at_mut(ys_at);
    let (added_a, added_b) = match part.added {
        Some((how, values)) => {
            let (a, b) = values.split_at(added_at(how, values.len()));
            (Some((how, a)), Some((how, b)))
        }
        None => (None, None),
    };
    let (next_a, next_b) = part.next.split_at(part.next.len() / 2);
    let a = Part {
        images: images_a,
        blocks: blocks_a,
        ys: ys_a,
        added: added_a,
        next: next_a,
        ..part
    };
    let b = Part {
        images: images_b,
        blocks: blocks_b,
        ys: ys_b,
        added: added_b,
        next: next_b,
        ..part
    };
    (a, b)
}

/// Where one span's sums go: an image's output `ys` (`channels` rows,
/// its part's) at `span`.
struct Out<'a> {
    ys: &'a mut [f32],
    channels: usize,
    span: Span,
}

/// What one tile reads and writes.
struct Tile<'a> {
    /// The block's `[input channel][tap][BLOCK]` weights for the planes.
    weights: &'a [f32],
    /// The block's bias to start from, or none to add to the sums there
    /// (the planes are not the first input channels).
    bias: Option<&'a [f32]>,
    planes: &'a [f32],
    geometry: &'a Geometry,
    start: usize,
    /// [`Geometry::columns`] of the tile's positions.
    columns: [u64; 3],
    /// [`Geometry::rows`] of the tile's positions where its columns have
    /// masks, else all set.
    rows: [u64; 3],
    /// [`Geometry::taps_of`] the tile's positions: the taps to sum.
    taps: Range<usize>,
    sums: *mut f32,
}

impl DirectConv {
    /// The convolution with OIHW `weights` (`channels_out` x `channels_in`
    /// x `side` x `side`) and `bias` (one value per output channel, or one
    /// for all).
    pub fn new(
        side: usize,
        dilation: usize,
        weights: &[f32],
        bias: &[f32],
        (channels_out, channels_in): (usize, usize),
        layout: Layout,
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
        })
    }

    /// The convolution for tract's `conv` at `node` of a decluttered
    /// `model`, if it is one this kernel computes and its weights and bias
    /// are constants: f32, one group, NCHW or CHW, either 3x3 of stride 1
    /// padded by its dilation (the image's size kept), or strided, not
    /// dilated and of at most `PATCHES_CHANNELS` (4) input channels (by its
    /// windows, [`Patches`]).
    pub fn replacing_conv(model: &TypedModel, node: &TypedNode, conv: &Conv) -> Option<DirectConv> {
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
            )
            .ok()
        } else {
            None
        }
    }

    /// The convolution of `input` (laid out as the op was made).
    pub fn run(&self, input: &Tensor) -> TractResult<Tensor> {
        self.run_on(&[input], tile_kernel())
    }

    /// The convolution of `inputs`, one per piece of the input channels
    /// (a 1x1 convolution over their concatenation), each laid out as the
    /// op was made.
    pub fn run_pieces(&self, inputs: &[&Tensor]) -> TractResult<Tensor> {
        self.run_on(inputs, tile_kernel())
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
        // SAFETY: f32 has no invalid bit patterns, and the rows copied out
        // below write every value of every channel of every image.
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
            transpose(sums, geometry.positions, ys, channels, channels, len);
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

/// A 1x1 convolution as tract's declutter leaves it: the product of an
/// input with constant f32 weights.
#[derive(Debug, Clone, PartialEq)]
struct Product {
    /// `[O, I]`.
    weights: Vec<f32>,
    channels_out: usize,
    channels_in: usize,
    /// The output's axis of the output channels.
    out_channels: usize,
    layout: Layout,
}

impl Product {
    /// tract's `product` at `node` of a decluttered `model`, if it is f32
    /// weights `[O, I]` times an input whose first axis longer than 1 but
    /// the images' (a batch's, [`Layout::Channels`]) is I, or whose last
    /// such axis is, into an output whose first or last such axis is O,
    /// the input's other axes following in their order.
    fn of(model: &TypedModel, node: &TypedNode, product: &EinSum) -> Option<Product> {
        let input = model.outlet_fact(*node.inputs.first()?).ok()?;
        let (weight_shape, weights) = constant_input::<f32>(model, node, 1)?;
        let output = node.outputs.first()?.fact.shape.as_concrete()?;
        let shape = input.shape.as_concrete()?;
        let plain = node.inputs.len() == 2
            && input.konst.is_none()
            && input.datum_type == f32::datum_type()
            && product.operating_dt == f32::datum_type()
            && product.q_params.is_none();
        let &[channels_out, channels_in] = weight_shape.as_slice() else {
            return None;
        };
        if !plain {
            return None;
        }
        // Where each axis is: (input, weights, output) positions.
        let mut axes = vec![];
        for axis in product.axes.iter_all_axes() {
            let at = |positions: &TVec<usize>| match positions.as_slice() {
                [] => Some(None),
                [p] => Some(Some(*p)),
                _ => None,
            };
            axes.push((
                at(&axis.inputs[0])?,
                at(&axis.inputs[1])?,
                at(&axis.outputs[0])?,
            ));
        }
        let (in_channels, _, _) = axes.iter().find(|a| a.1 == Some(1) && a.2.is_none())?;
        let (_, _, out_channels) = axes.iter().find(|a| a.1 == Some(0) && a.0.is_none())?;
        let (in_channels, out_channels) = ((*in_channels)?, (*out_channels)?);
        let ones = |shape: &[usize]| shape.iter().all(|&d| d == 1);
        // Every other axis: the input's on one side of its channels, in
        // the same order on one side of the output's; or of length 1.
        let mut after = vec![];
        for &(i, w, o) in &axes {
            match (i, w, o) {
                (_, Some(_), _) => (),
                (Some(i), None, _) if shape[i] == 1 => (),
                (None, None, Some(o)) if output[o] == 1 => (),
                (Some(i), None, Some(o)) => after.push((i, o)),
                _ => return None,
            }
        }
        after.sort();
        let in_order = after.windows(2).all(|w| w[0].1 < w[1].1);
        // The images: the leading axes before the channels of both.
        let leading = after
            .iter()
            .take_while(|&&(i, o)| i < in_channels && o < out_channels)
            .count();
        let (images, positions) = after.split_at(leading);
        // Channels first: only ones before them but the images, the
        // positions after; last: the positions before, ones after.
        let side = |shape: &[usize], channels: usize, images: &[usize], positions: &[usize]| {
            let ones_before = shape[..channels]
                .iter()
                .enumerate()
                .all(|(axis, &d)| d == 1 || images.contains(&axis));
            if ones_before && positions.iter().all(|&p| p > channels) {
                Some(false)
            } else if ones(&shape[channels + 1..]) && positions.iter().all(|&p| p < channels) {
                Some(true)
            } else {
                None
            }
        };
        let ins = |axes: &[(usize, usize)]| axes.iter().map(|a| a.0).collect::<Vec<_>>();
        let outs = |axes: &[(usize, usize)]| axes.iter().map(|a| a.1).collect::<Vec<_>>();
        let input_channels_last = side(shape, in_channels, &ins(images), &ins(positions))?;
        let output_channels_last = side(output, out_channels, &outs(images), &outs(positions))?;
        // With the channels last on both sides the images are positions.
        let images = if input_channels_last && output_channels_last {
            1
        } else {
            images.iter().map(|&(i, _)| shape[i]).product()
        };
        (in_order
            && shape[in_channels] == channels_in
            && output[out_channels] == channels_out
            && shape.iter().product::<usize>() / channels_in.max(1)
                == output.iter().product::<usize>() / channels_out.max(1))
        .then_some(())?;
        Some(Product {
            weights,
            channels_out,
            channels_in,
            out_channels,
            layout: Layout::Channels {
                images,
                output_shape: output.into(),
                input_channels_last,
                output_channels_last,
            },
        })
    }
}

/// The convolution for `node` of a decluttered `model` (tract's `Conv`
/// or the product of a 1x1 one, see [`DirectConv::replacing_conv`] and
/// [`Product::of`]), with the outlet it replaces: for a product, the sum
/// of it and the products added to it (see [`summed_with`]), then that
/// sum plus the convolution's bias (see [`bias_after`]); where that
/// outlet feeds only a ReLU or a PReLU of one slope (see [`Activation`]),
/// the activation's output, the activation then the kernel's. It reads
/// one input per piece of its input channels, then the added input if
/// it takes one.
pub(super) fn replacing(model: &TypedModel, node: &TypedNode) -> Option<Replacement<DirectConv>> {
    let input = *node.inputs.first()?;
    let mut found = if let Some(conv) = node.op_as::<Conv>() {
        Replacement {
            op: DirectConv::replacing_conv(model, node, conv)?,
            inputs: tvec![input],
            replaced: OutletId::new(node.id, 0),
        }
    } else {
        let product = Product::of(model, node, node.op_as::<EinSum>()?)?;
        let out_channels = product.out_channels;
        let (others, sum) = summed_with(model, node, &product);
        let (bias, replaced) = match bias_after(model, model.node(sum), out_channels) {
            Some((bias, add)) => (bias, OutletId::new(add, 0)),
            None => (vec![0.0], OutletId::new(sum, 0)),
        };
        let mut inputs = tvec![input];
        let mut pieces = tvec![product.channels_in];
        let mut rows: Vec<Vec<f32>> = product
            .weights
            .chunks_exact(product.channels_in.max(1))
            .map(<[f32]>::to_vec)
            .collect();
        for (at, other) in &others {
            inputs.push(*model.node(*at).inputs.first()?);
            pieces.push(other.channels_in);
            for (row, more) in rows
                .iter_mut()
                .zip(other.weights.chunks_exact(other.channels_in.max(1)))
            {
                row.extend_from_slice(more);
            }
        }
        let channels_in = pieces.iter().sum();
        let weights: Vec<f32> = rows.concat();
        let mut op = DirectConv::new(
            1,
            0,
            &weights,
            &bias,
            (product.channels_out, channels_in),
            product.layout,
        )
        .ok()?;
        op.pieces = pieces;
        Replacement {
            op,
            inputs,
            replaced,
        }
    };
    if let Some((other, how, add)) = added_after(model, model.node(found.replaced.node), &found.op)
    {
        found.inputs.push(other);
        found.op.added = Some(how);
        found.replaced = OutletId::new(add, 0);
    }
    if let Some((activation, last)) = activation_after(model, model.node(found.replaced.node)) {
        found.op.activation = activation;
        found.replaced = OutletId::new(last, 0);
    }
    let pooled = max_after(model, model.node(found.replaced.node), &found.op)
        .filter(|_| found.op.added.is_none());
    if let Some((k, pool)) = pooled {
        let Layout::Channels { output_shape, .. } = &mut found.op.layout else {
            return None;
        };
        if let Some(width) = output_shape.last_mut() {
            *width = 1;
        }
        found.op.pooled = Some(k);
        found.replaced = OutletId::new(pool, 0);
    }
    Some(found)
}

/// The products added to `node`'s `product`, each with its node, and the
/// node of their sum (`node` itself where there are none): tract's
/// declutter makes a 1x1 convolution over a `Concat` one product per
/// concatenated input and the sum of those (`a + b`, then `+ c`, ...),
/// each product of that input and its slice of the weights. Where
/// `node`'s one successor is such an `Add` and the other term a product
/// of the same output, layout and channel axis whose one successor is
/// that `Add`, the sum is one convolution over the inputs' channels in
/// turn, and so on up the sums.
fn summed_with(
    model: &TypedModel,
    node: &TypedNode,
    product: &Product,
) -> (TVec<(usize, Product)>, usize) {
    let mut others = tvec![];
    let mut sum = node.id;
    let output = &node.outputs[0].fact;
    loop {
        let next = (|| {
            let [successor] = model.node(sum).outputs.first()?.successors.as_slice() else {
                return None;
            };
            let add = model.node(successor.node);
            let is_add = add.op_as::<TypedBinOp>()?.0.is::<Add>();
            let term = *add.inputs.get(1 - successor.slot)?;
            let other = model.node(term.node);
            let alone = other.outputs.first()?.successors.len() == 1;
            (is_add
                && add.inputs.len() == 2
                && add.outputs.first()?.fact == *output
                && alone
                && term.slot == 0)
                .then_some(())?;
            let found = Product::of(model, other, other.op_as::<EinSum>()?)?;
            (found.channels_out == product.channels_out
                && found.out_channels == product.out_channels
                && found.layout == product.layout)
                .then_some((add.id, other.id, found))
        })();
        let Some((add, other, found)) = next else {
            break;
        };
        others.push((other, found));
        sum = add;
    }
    (others, sum)
}

/// Where `node`'s output, that of the 1x1 convolution `op` (channels
/// first, `[N, C, M, K]`, N its images), feeds alone tract's f32 max pool
/// over its whole last axis (`MaxPool` of NCHW with a (1, K) window, no
/// padding or indices, into `[N, C, M, 1]`): K and the pool's node. Only where the
/// positions go by whole runs of K in every span and are at least two
/// tiles (not the per-position sums of the narrowest products).
fn max_after(model: &TypedModel, node: &TypedNode, op: &DirectConv) -> Option<(usize, usize)> {
    let [successor] = node.outputs.first()?.successors.as_slice() else {
        return None;
    };
    let pool = model.node(successor.node);
    let max = pool.op_as::<MaxPool>()?;
    let spec = &max.pool_spec;
    let input = node.outputs.first()?.fact.shape.as_concrete()?;
    let output = pool.outputs.first()?.fact.shape.as_concrete()?;
    let &[n, channels, m, k] = input else {
        return None;
    };
    let ones = |v: &Option<TVec<usize>>| v.as_ref().is_none_or(|v| v.iter().all(|&d| d == 1));
    let channels_first = matches!(
        op.layout,
        Layout::Channels {
            images,
            output_channels_last: false,
            ..
        } if images == n
    );
    (channels_first
        && op.side == 1
        && channels == op.channels_out
        && node.outputs.first()?.fact.datum_type == f32::datum_type()
        && max.with_index_outputs.is_none()
        && spec.data_format == DataFormat::NCHW
        && matches!(spec.padding, PaddingSpec::Valid)
        && ones(&spec.dilations)
        && spec.kernel_shape.as_slice() == [1, k]
        && output == [n, channels, m, 1]
        && k > 0
        && (SPAN.is_multiple_of(k) || m * k <= SPAN)
        && m * k >= 2 * 48)
        .then_some((k, pool.id))
}

/// The activation `node`'s output feeds alone, and its last node: a
/// ReLU, or a PReLU of one slope.
fn activation_after(model: &TypedModel, node: &TypedNode) -> Option<(Activation, usize)> {
    let output = &node.outputs.first()?.fact;
    if output.datum_type != f32::datum_type() {
        return None;
    }
    let same = f32::fact(output.shape.clone());
    // The node at `at` if it is the binary `op` of its input there and a
    // constant of one value, into an f32 output of `node`'s shape; with
    // that value.
    let with_constant = |at: &InletId, op: fn(&TypedBinOp) -> bool| {
        let next = model.node(at.node);
        let binary = next.op_as::<TypedBinOp>()?;
        let (shape, values) = constant_input::<f32>(model, next, 1 - at.slot)?;
        let &[value] = values.as_slice() else {
            return None;
        };
        (op(binary)
            && next.inputs.len() == 2
            && shape.iter().all(|&d| d == 1)
            && next.outputs.first()?.fact == same)
            .then_some((next, value))
    };
    let only = |next: &TypedNode| match next.outputs.first()?.successors.as_slice() {
        [one] => Some(*one),
        _ => None,
    };
    let is_max: fn(&TypedBinOp) -> bool = |op| op.0.is::<Max>();
    match node.outputs.first()?.successors.as_slice() {
        [relu] => {
            let (max, zero) = with_constant(relu, is_max)?;
            (zero == 0.0).then_some((Activation::Relu, max.id))
        }
        [a, b] => {
            let (positive, negative) = if with_constant(a, is_max).is_some() {
                (a, b)
            } else {
                (b, a)
            };
            let (max, zero) = with_constant(positive, is_max)?;
            let (min, other_zero) = with_constant(negative, |op| op.0.is::<Min>())?;
            let (mul, slope) = with_constant(&only(min)?, |op| op.0.is::<Mul>())?;
            let (from_max, from_mul) = (only(max)?, only(mul)?);
            let sum = model.node(from_max.node);
            let adds = sum.op_as::<TypedBinOp>().is_some_and(|op| op.0.is::<Add>());
            (zero == 0.0
                && other_zero == 0.0
                && adds
                && from_mul.node == sum.id
                && from_mul.slot != from_max.slot
                && sum.inputs.len() == 2
                && sum.outputs.first()?.fact == same)
                .then_some((Activation::PRelu { slope }, sum.id))
        }
        _ => None,
    }
}

/// [`DirectConv::add`] through one `activation`, its own loop.
#[inline(always)]
fn add_each(
    ys: &mut [f32],
    (values, how, positions, span): (&[f32], Added, usize, Range<usize>),
    activation: impl Fn(f32) -> f32,
) {
    for (o, ys) in ys.chunks_exact_mut(positions).enumerate() {
        let ys = &mut ys[span.clone()];
        match how {
            Added::Same => {
                let values = &values[o * positions..][span.clone()];
                for (y, value) in ys.iter_mut().zip(values) {
                    *y = activation(*y + value);
                }
            }
            Added::PerChannel => {
                let value = values[o];
                for y in ys {
                    *y = activation(*y + value);
                }
            }
        }
    }
}

/// Where `node` (the convolution `op`'s last node so far) has one
/// successor, an f32 `Add` of its output and another input into the same
/// shape (which is then not computed from the convolution: every node of
/// it up to `node` has that one successor): that input,
/// how it lines up with the output (the same shape, or one value per
/// channel, [`Added`]), and the `Add`'s node. Only where the output's
/// channels come first and it is not pooled.
fn added_after(
    model: &TypedModel,
    node: &TypedNode,
    op: &DirectConv,
) -> Option<(OutletId, Added, usize)> {
    let output = &node.outputs.first()?.fact;
    let [next] = node.outputs.first()?.successors.as_slice() else {
        return None;
    };
    let add = model.node(next.node);
    let adds = add.op_as::<TypedBinOp>().is_some_and(|op| op.0.is::<Add>());
    let other = *add.inputs.get(1 - next.slot)?;
    let fact = model.outlet_fact(other).ok()?;
    let (shape, theirs) = (output.shape.as_concrete()?, fact.shape.as_concrete()?);
    let (channels_first, images) = match &op.layout {
        Layout::Channels {
            images,
            output_channels_last,
            ..
        } => (!output_channels_last, *images),
        _ => (true, 1),
    };
    let how = if theirs == shape {
        Added::Same
    } else {
        // The output's leading axes (the images', the channels) then ones.
        let leading = theirs
            .iter()
            .rposition(|&d| d != 1)
            .map_or(0, |last| last + 1);
        let per_channel = matches!(op.layout, Layout::Channels { .. })
            && theirs.len() == shape.len()
            && theirs[..leading] == shape[..leading]
            && theirs[leading..].iter().all(|&d| d == 1)
            && theirs.iter().product::<usize>() == op.channels_out * images;
        per_channel.then_some(Added::PerChannel)?
    };
    (adds
        && add.inputs.len() == 2
        && channels_first
        && op.pooled.is_none()
        && fact.datum_type == f32::datum_type()
        && add.outputs.first()?.fact == *output)
        .then_some((other, how, add.id))
}

/// Where `node`'s output has one successor, an f32 `Add` of a constant
/// of length 1 on every axis but `channels` (or a scalar), into a sum
/// of `node`'s output shape: that constant's values and the `Add`'s node.
fn bias_after(model: &TypedModel, node: &TypedNode, channels: usize) -> Option<(Vec<f32>, usize)> {
    let [successor] = node.outputs.first()?.successors.as_slice() else {
        return None;
    };
    let add = model.node(successor.node);
    let op = add.op_as::<TypedBinOp>()?;
    let other = 1 - successor.slot;
    let (shape, values) = constant_input::<f32>(model, add, other)?;
    let output = &node.outputs.first()?.fact;
    let per_channel = shape.len() == output.rank()
        && shape
            .iter()
            .enumerate()
            .all(|(axis, &d)| d == 1 || axis == channels);
    let same_shape = add.outputs.first()?.fact == f32::fact(output.shape.clone());
    (op.0.is::<Add>()
        && output.datum_type == f32::datum_type()
        && (per_channel || shape.is_empty())
        && same_shape
        && add.inputs.len() == 2)
        .then_some((values, add.id))
}

thread_local! {
    /// The phases of the rows a span of [`Patches`] reads.
    static PHASES: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };

    /// The planes and sums of the convolutions this thread runs, reused
    /// from one to the next (grown to the largest).
    static SCRATCH: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// A cursor over the cache lines of `values` to prefetch into L2, as
/// many per [`step`](Prefetch::step) as spread them over `steps`.
struct Prefetch<'a> {
    values: &'a [f32],
    at: usize,
    per_step: usize,
}

impl<'a> Prefetch<'a> {
    /// Values per cache line.
    const LINE: usize = 16;

    fn new(values: &'a [f32], steps: usize) -> Prefetch<'a> {
        let lines = values.len().div_ceil(Self::LINE);
        Prefetch {
            values,
            at: 0,
            per_step: lines.div_ceil(steps.max(1)) * Self::LINE,
        }
    }

    /// Prefetches the next share of lines (on x86; elsewhere nothing).
    #[inline(always)]
    fn step(&mut self) {
        let end = (self.at + self.per_step).min(self.values.len());
        #[cfg(target_arch = "x86_64")]
        for at in (self.at..end).step_by(Self::LINE) {
            // SAFETY: `at` is inside `values`; a prefetch reads nothing
            // into registers and never faults. SSE is x86-64's baseline.
            unsafe {
                use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T1};
                _mm_prefetch::<_MM_HINT_T1>(self.values.as_ptr().add(at).cast());
            }
        }
        self.at = end;
    }
}

/// Gives each [`DirectConv`] of an optimised `model` the weights of the
/// one its plan runs after it (tract's order of evaluation, which keeps
/// memory low), to prefetch while it runs ([`DirectConv`]'s `next`).
pub(super) fn prefetch_next(model: &mut TypedModel) -> TractResult<()> {
    let order: Vec<usize> = model
        .eval_order_opt_ram()?
        .into_iter()
        .filter(|&id| model.node(id).op_is::<DirectConv>())
        .collect();
    for pair in order.windows(2) {
        let next = model
            .node(pair[1])
            .op_as::<DirectConv>()
            .map(|op| Arc::clone(&op.weights));
        if let Some(op) = model.node_mut(pair[0]).op_as_mut::<DirectConv>() {
            op.next = next;
        }
    }
    Ok(())
}

/// The first `len` values of `buffer`, grown to hold them.
fn grown(buffer: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buffer.len() < len {
        buffer.resize(len, 0.0);
    }
    &mut buffer[..len]
}

/// The maximum of `activation` over `sums` as tract's pool takes it: from
/// f32::MIN, a value replaces the maximum only when greater (so a NaN
/// never does). Kept in 16 running maxima (lane i those of the values at
/// i modulo 16), then over the lanes: the same maximum, but for which of
/// two zeros of opposite signs it is.
#[inline(always)]
fn max_of(sums: &[f32], activation: impl Fn(f32) -> f32) -> f32 {
    const LANES: usize = 16;
    let greater = |max: f32, value: f32| if value > max { value } else { max };
    let mut maxima = [f32::MIN; LANES];
    let mut chunks = sums.chunks_exact(LANES);
    for chunk in &mut chunks {
        for (max, &sum) in maxima.iter_mut().zip(chunk) {
            *max = greater(*max, activation(sum));
        }
    }
    for &sum in chunks.remainder() {
        maxima[0] = greater(maxima[0], activation(sum));
    }
    maxima.into_iter().fold(f32::MIN, greater)
}

/// Whether [`substitute_decluttered`](super::substitute_decluttered)
/// puts [`DirectConv`] in tract's place on this CPU: x86-64 with AVX2 and
/// FMA (or AVX-512).
pub(super) fn runs_here() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2")
        && std::arch::is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// The fastest tile this CPU has.
fn tile_kernel() -> TileKernel {
    tile_kernels()[0]
}

/// Every tile this CPU has, fastest first, the portable one last.
fn tile_kernels() -> Vec<TileKernel> {
    let mut kernels = vec![];
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            kernels.push(TileKernel {
                tile: 3 * 16,
                lanes: 16,
                run: |tile| {
                    // SAFETY: AVX-512F is present (checked above).
                    unsafe { x86::tile_avx512(tile) }
                },
                convolve: |conv, part, kernel| {
                    // SAFETY: as above.
                    unsafe { x86::convolve_avx512(conv, part, kernel) }
                },
                max_runs: |runs, ys, out_row, activation| {
                    // SAFETY: as above.
                    unsafe { x86::max_runs_avx512(runs, ys, out_row, activation) }
                },
            });
        }
        if runs_here() {
            kernels.push(TileKernel {
                tile: 3 * 8,
                lanes: 8,
                run: |tile| {
                    // SAFETY: AVX2 and FMA are present (checked above).
                    unsafe { x86::tile_avx2(tile) }
                },
                convolve: |conv, part, kernel| {
                    // SAFETY: as above.
                    unsafe { x86::convolve_avx2(conv, part, kernel) }
                },
                max_runs: |_, _, _, _| false,
            });
        }
    }
    kernels.push(PORTABLE);
    kernels
}

/// Positions per portable tile.
const PORTABLE_TILE: usize = 8;

const PORTABLE: TileKernel = TileKernel {
    tile: PORTABLE_TILE,
    lanes: PORTABLE_TILE,
    run: portable_tile,
    convolve: DirectConv::run_part,
    max_runs: |_, _, _, _| false,
};

/// The reference tile, in plain Rust: a lane its tap's row or column
/// mask clears reads zero.
fn portable_tile(tile: &Tile) {
    let geometry = tile.geometry;
    let mut sums = [[0.0f32; PORTABLE_TILE]; BLOCK];
    for (o, sums) in sums.iter_mut().enumerate() {
        *sums = match tile.bias {
            Some(bias) => [bias[o]; PORTABLE_TILE],
            // SAFETY: as for the stores below.
            None => unsafe {
                std::ptr::read_unaligned(tile.sums.add(o * geometry.positions + tile.start).cast())
            },
        };
    }
    for (channel, weights) in tile.weights.chunks_exact(geometry.taps * BLOCK).enumerate() {
        let plane = &tile.planes[channel * geometry.plane..];
        for (t, (tap, weights)) in geometry
            .offsets()
            .iter()
            .zip(weights.chunks_exact(BLOCK))
            .enumerate()
        {
            if !tile.taps.contains(&t) {
                continue;
            }
            let mask =
                tile.columns[column_of(t, geometry.taps)] & tile.rows[row_of(t, geometry.taps)];
            let xs: [f32; PORTABLE_TILE] = std::array::from_fn(|p| {
                if mask & (1 << p) != 0 {
                    plane[tile.start + tap + p]
                } else {
                    0.0
                }
            });
            for (sums, w) in sums.iter_mut().zip(weights) {
                for (sum, x) in sums.iter_mut().zip(xs) {
                    *sum += w * x;
                }
            }
        }
    }
    for (o, sums) in sums.iter().enumerate() {
        let at = o * geometry.positions + tile.start;
        // SAFETY: `tile.sums` holds BLOCK rows of `positions`, and a tile
        // starts at most PORTABLE_TILE before the end of a row.
        unsafe {
            std::ptr::copy_nonoverlapping(sums.as_ptr(), tile.sums.add(at), PORTABLE_TILE);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    //! The tiles in AVX-512 (eight channels by three vectors of 16
    //! positions) and AVX2 (four channels by three vectors of 8, twice):
    //! 24 and 12 sums in registers, one broadcast weight per channel and
    //! one unaligned load per vector for each input channel and tap, the
    //! taps left and right of the centre and the lanes past a 1x1
    //! convolution's positions masked (zeroing masked loads, which read
    //! nothing in the masked lanes).

    use super::{
        column_of, row_of, Activation, DirectConv, Part, Runs, Tile, TileKernel, BLOCK, MAX_TAPS,
    };
    use std::arch::x86_64::*;
    use std::ops::Range;
    use tract_onnx::tract_core::internal::TractResult;

    /// [`DirectConv::run_part`] in AVX-512.
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn convolve_avx512(
        conv: &DirectConv,
        part: Part<'_>,
        kernel: TileKernel,
    ) -> TractResult<()> {
        conv.run_part(part, kernel)
    }

    /// [`DirectConv::run_part`] in AVX2 and FMA.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn convolve_avx2(
        conv: &DirectConv,
        part: Part<'_>,
        kernel: TileKernel,
    ) -> TractResult<()> {
        conv.run_part(part, kernel)
    }

    /// [`TileKernel::max_runs`](super::TileKernel) in AVX-512, for runs
    /// of a multiple of 16: per run, 16 running maxima of its activated
    /// sums (lane i those at i modulo 16, from `f32::MIN`, each replaced
    /// only by a greater value: `vmaxps` with the value first), then 16
    /// runs' maxima at once, halving each run's lanes four times across
    /// pairs of runs (their vectors' halves, then quarters, shuffled
    /// together), one store of 16 outputs (a span's last runs, fewer than
    /// 16, with the others' lanes from `f32::MIN`, one masked store).
    /// Every run is taken here. A run's maximum is
    /// [`max_of`](super::max_of)'s, but for which of two zeros of
    /// opposite signs it is.
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn max_runs_avx512(
        runs: Runs,
        ys: &mut [f32],
        out_row: usize,
        activation: Activation,
    ) -> bool {
        const LANES: usize = 16;
        let Runs {
            sums,
            row,
            len,
            k,
            channels,
        } = runs;
        if k == 0 || !k.is_multiple_of(LANES) {
            return false;
        }
        let zero = _mm512_setzero_ps();
        let slope = _mm512_set1_ps(match activation {
            Activation::PRelu { slope } => slope,
            _ => 0.0,
        });
        // As `Activation::apply`: `vmaxps` and `vminps` give their second
        // operand, 0, for a NaN, as f32::max and f32::min do.
        let activate = |v: __m512| match activation {
            Activation::None => v,
            Activation::Relu => _mm512_max_ps(v, zero),
            Activation::PRelu { .. } => _mm512_add_ps(
                _mm512_max_ps(v, zero),
                _mm512_mul_ps(slope, _mm512_min_ps(v, zero)),
            ),
        };
        // Output lane r of the last halving holds run 4 (r % 4) + r / 4.
        let order = _mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15);
        let count = len / k;
        for o in 0..channels {
            let sums = &sums[o * row..][..count * k];
            let ys = &mut ys[o * out_row..][..count];
            let mut done = 0;
            while done < count {
                // 16 runs at a time, the last group's missing ones f32::MIN.
                let n = (count - done).min(LANES);
                let mut maxima = [_mm512_set1_ps(f32::MIN); LANES];
                for (r, max) in maxima.iter_mut().enumerate().take(n) {
                    for values in sums[(done + r) * k..][..k].chunks_exact(LANES) {
                        // SAFETY: `values` holds 16 values.
                        let v = activate(unsafe { _mm512_loadu_ps(values.as_ptr()) });
                        *max = _mm512_max_ps(v, *max);
                    }
                }
                // Pairs of runs: halves of 256 bits, then quarters of 128, then
                // pairs and single values within the quarters.
                let mut pairs = LANES;
                for level in 0..4 {
                    pairs /= 2;
                    for i in 0..pairs {
                        let (a, b) = (maxima[2 * i], maxima[2 * i + 1]);
                        let (low, high) = match level {
                            0 => (
                                _mm512_shuffle_f32x4::<0x44>(a, b),
                                _mm512_shuffle_f32x4::<0xEE>(a, b),
                            ),
                            1 => (
                                _mm512_shuffle_f32x4::<0x88>(a, b),
                                _mm512_shuffle_f32x4::<0xDD>(a, b),
                            ),
                            2 => (
                                _mm512_shuffle_ps::<0x44>(a, b),
                                _mm512_shuffle_ps::<0xEE>(a, b),
                            ),
                            _ => (
                                _mm512_shuffle_ps::<0x88>(a, b),
                                _mm512_shuffle_ps::<0xDD>(a, b),
                            ),
                        };
                        maxima[i] = _mm512_max_ps(low, high);
                    }
                }
                let max = _mm512_permutexvar_ps(order, maxima[0]);
                // SAFETY: `ys` holds `count` values, n of them from `done`.
                unsafe {
                    _mm512_mask_storeu_ps(
                        ys.as_mut_ptr().add(done),
                        ((1u32 << n) - 1) as __mmask16,
                        max,
                    )
                };
                done += n;
            }
        }
        true
    }

    macro_rules! tile {
        ($name:ident, $masked_tile:ident, $body:ident, $feature:literal, $vector:ty, $lanes:literal, $channels:literal,
         $vectors:literal, $splat:ident, $load:ident, $fmadd:ident, $store:ident,
         $mask:ty, $mask_of:expr, $masked_load:expr) => {
            /// The block's channels `$channels` at a time, 1x1 tiles with
            /// plain loads, 3x3 ones with the tile's column masks; a
            /// vector whose lanes a tap's masks (its row's and its
            /// column's) clear all is not read through that tap, nor its
            /// products summed (the last vectors at a 1x1 convolution's
            /// end, the first and last rows' at 12 x 12 with dilation 2,
            /// the edge columns' of a convolution by phases, [`Geometry`]).
            ///
            /// # Safety
            /// The CPU has the target feature; `tile` is one of
            /// [`DirectConv::run`](super::DirectConv)'s (its planes and sums hold
            /// the tile's positions for every tap).
            #[target_feature(enable = $feature)]
            pub(super) unsafe fn $name(tile: &Tile) {
                let geometry = tile.geometry;
                // SAFETY: as for the body.
                unsafe {
                    if tile.columns == [u64::MAX; 3] {
                        let all: [Range<usize>; MAX_TAPS] = std::array::from_fn(|_| 0..$vectors);
                        if geometry.taps == 1 {
                            $body::<1, false>(tile, &all, |_, _, at| $load(at));
                        } else {
                            $body::<MAX_TAPS, false>(tile, &all, |_, _, at| $load(at));
                        }
                    } else {
                        $masked_tile(tile);
                    }
                }
            }

            /// The tile with masks: its own function, so that the
            /// unmasked tile's code stays as compact as without them.
            ///
            /// # Safety
            /// As for the tile.
            #[target_feature(enable = $feature)]
            #[inline(never)]
            unsafe fn $masked_tile(tile: &Tile) {
                let geometry = tile.geometry;
                // SAFETY: as for the body.
                unsafe {
                    {
                        let lanes =
                            |bits: u64, v: usize| (bits >> (v * $lanes)) & ((1 << $lanes) - 1);
                        let masks: [[$mask; $vectors]; 3] = std::array::from_fn(|column| {
                            let bits = tile.columns[column];
                            std::array::from_fn(|v| $mask_of(lanes(bits, v)))
                        });
                        // Per tap, the vectors from the first to the last
                        // any of whose lanes it reads.
                        let read: [Range<usize>; MAX_TAPS] = std::array::from_fn(|t| {
                            let bits = tile.rows[row_of(t, geometry.taps)]
                                & tile.columns[column_of(t, geometry.taps)];
                            let read = |v: &usize| lanes(bits, *v) != 0;
                            let first = (0..$vectors).find(read).unwrap_or($vectors);
                            let end = (0..$vectors).rev().find(read).map_or(first, |v| v + 1);
                            first..end
                        });
                        let masked = |column: usize, v: usize, at: *const f32| {
                            // The centre column's taps read inside the image.
                            if column == 1 {
                                $load(at)
                            } else {
                                $masked_load(masks[column][v], at)
                            }
                        };
                        let all = read.iter().all(|read| *read == (0..$vectors));
                        match (geometry.taps == 1, all) {
                            (true, true) => $body::<1, false>(tile, &read, masked),
                            (true, false) => $body::<1, true>(tile, &read, masked),
                            (false, true) => $body::<MAX_TAPS, false>(tile, &read, masked),
                            (false, false) => $body::<MAX_TAPS, true>(tile, &read, masked),
                        }
                    }
                }
            }

            /// The tile of a kernel of `TAPS` taps (the geometry's), the
            /// loops over them unrolled; where `RANGED`, each tap's vectors
            /// those it `read`s, else all.
            ///
            /// # Safety
            /// As for the tile; `load(column, vector, at)` reads the vector
            /// at `at`, the `vector`th of the tile, through a tap of
            /// `column`.
            #[target_feature(enable = $feature)]
            #[inline]
            unsafe fn $body<const TAPS: usize, const RANGED: bool>(
                tile: &Tile,
                read: &[Range<usize>; MAX_TAPS],
                load: impl Fn(usize, usize, *const f32) -> $vector,
            ) {
                let geometry = tile.geometry;
                let channels = tile.weights.len() / (TAPS * BLOCK);
                let taps = if TAPS == 1 { 0..1 } else { tile.taps.clone() };
                for first in (0..BLOCK).step_by($channels) {
                    // SAFETY: every plane holds `positions` plus the last
                    // tap's offset values, and the tile ends at or before
                    // `positions`, or (a 1x1 convolution's input read in
                    // place) holds the positions whose lanes are not
                    // masked; the weights hold taps · BLOCK per channel;
                    // the sums BLOCK rows of `positions`.
                    unsafe {
                        let row =
                            |o: usize| tile.sums.add((first + o) * geometry.positions + tile.start);
                        let mut sums: [[$vector; $vectors]; $channels] =
                            std::array::from_fn(|o| match tile.bias {
                                Some(bias) => [$splat(bias[first + o]); $vectors],
                                None => std::array::from_fn(|v| $load(row(o).add(v * $lanes))),
                            });
                        // The products of the vectors `$from..$to` through
                        // tap `$tap` at `$offset`, for every input channel.
                        macro_rules! by_channels {
                            ($from:literal, $to:literal, $tap:expr, $offset:expr) => {
                                let column = column_of($tap, TAPS);
                                for channel in 0..channels {
                                    let at = tile
                                        .planes
                                        .as_ptr()
                                        .add(channel * geometry.plane + tile.start + $offset);
                                    let w = tile
                                        .weights
                                        .as_ptr()
                                        .add((channel * TAPS + $tap) * BLOCK + first);
                                    let xs: [$vector; $vectors] = std::array::from_fn(|v| {
                                        if ($from..$to).contains(&v) {
                                            load(column, v, at.add(v * $lanes))
                                        } else {
                                            $splat(0.0)
                                        }
                                    });
                                    for (o, sums) in sums.iter_mut().enumerate() {
                                        let weight = $splat(*w.add(o));
                                        for (v, (sum, x)) in sums.iter_mut().zip(xs).enumerate() {
                                            if ($from..$to).contains(&v) {
                                                *sum = $fmadd(x, weight, *sum);
                                            }
                                        }
                                    }
                                }
                            };
                        }
                        if RANGED {
                            // Tap by tap, each its column's vectors, every
                            // range its own loop over the channels.
                            for tap in taps.clone() {
                                let offset = geometry.offsets[tap];
                                let read = &read[tap];
                                match (read.start, read.end) {
                                    (0, $vectors) => {
                                        by_channels!(0, $vectors, tap, offset);
                                    }
                                    (0, 2) => {
                                        by_channels!(0, 2, tap, offset);
                                    }
                                    (1, $vectors) => {
                                        by_channels!(1, $vectors, tap, offset);
                                    }
                                    (0, 1) => {
                                        by_channels!(0, 1, tap, offset);
                                    }
                                    (1, 2) => {
                                        by_channels!(1, 2, tap, offset);
                                    }
                                    (2, $vectors) => {
                                        by_channels!(2, $vectors, tap, offset);
                                    }
                                    _ => {}
                                }
                            }
                        } else {
                            for channel in 0..channels {
                                let plane = tile
                                    .planes
                                    .as_ptr()
                                    .add(channel * geometry.plane + tile.start);
                                let mut w = tile
                                    .weights
                                    .as_ptr()
                                    .add((channel * TAPS + taps.start) * BLOCK + first);
                                for (t, &offset) in
                                    geometry.offsets[taps.clone()].iter().enumerate()
                                {
                                    let at = plane.add(offset);
                                    let column = column_of(taps.start + t, TAPS);
                                    let xs: [$vector; $vectors] = std::array::from_fn(|v| {
                                        load(column, v, at.add(v * $lanes))
                                    });
                                    for (o, sums) in sums.iter_mut().enumerate() {
                                        let weight = $splat(*w.add(o));
                                        for (sum, x) in sums.iter_mut().zip(xs) {
                                            *sum = $fmadd(x, weight, *sum);
                                        }
                                    }
                                    w = w.add(BLOCK);
                                }
                            }
                        }
                        for (o, sums) in sums.iter().enumerate() {
                            for (v, sum) in sums.iter().enumerate() {
                                $store(row(o).add(v * $lanes), *sum);
                            }
                        }
                    }
                }
            }
        };
    }

    tile!(
        tile_avx512,
        masked_tile_avx512,
        body_avx512,
        "avx512f",
        __m512,
        16,
        8,
        3,
        _mm512_set1_ps,
        _mm512_loadu_ps,
        _mm512_fmadd_ps,
        _mm512_storeu_ps,
        __mmask16,
        |bits: u64| bits as __mmask16,
        |mask, at| _mm512_maskz_loadu_ps(mask, at)
    );
    tile!(
        tile_avx2,
        masked_tile_avx2,
        body_avx2,
        "avx2,fma",
        __m256,
        8,
        4,
        3,
        _mm256_set1_ps,
        _mm256_loadu_ps,
        _mm256_fmadd_ps,
        _mm256_storeu_ps,
        __m256i,
        // Lane i all ones where bit i is set.
        |bits: u64| {
            let lanes = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
            let set = _mm256_and_si256(_mm256_set1_epi32(bits as i32 & 0xff), lanes);
            _mm256_cmpeq_epi32(set, lanes)
        },
        |mask, at| _mm256_maskload_ps(at, mask)
    );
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernels::substitute_decluttered;
    use crate::model::kernels::testing::{against_tract, assert_close, values};
    use tract_onnx::tract_core::ops::cnn::PoolSpec;

    /// tract's convolution: a one-node model of `Conv` with constant
    /// weights and bias, and its input.
    fn tract_conv(
        data_format: DataFormat,
        input: &[usize],
        channels_out: usize,
        kernel: usize,
        stride: usize,
        padding: PaddingSpec,
        dilation: usize,
    ) -> TractResult<(TypedModel, Tensor)> {
        let channels_in = input[input.len() - 3];
        let spec = PoolSpec::new(
            data_format,
            tvec![kernel, kernel],
            padding,
            Some(tvec![dilation, dilation]),
            Some(tvec![stride, stride]),
            channels_in,
            channels_out,
        );
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(input))?;
        let y = wire_conv(&mut model, "conv", x, spec, 1)?;
        model.select_output_outlets(&[y])?;
        let x = Tensor::from_shape(input, &values(input.iter().product(), 3))?;
        Ok((model, x))
    }

    /// tract's convolution of `spec` (OIHW, one group) on `x`, its
    /// weights and bias constants from `seed` and the one after.
    fn wire_conv(
        model: &mut TypedModel,
        name: &str,
        x: OutletId,
        spec: PoolSpec,
        seed: usize,
    ) -> TractResult<OutletId> {
        let (channels_in, channels_out) = (spec.input_channels, spec.output_channels);
        let kernel: TVec<usize> = spec.kernel_shape.clone();
        let taps: usize = kernel.iter().product();
        let conv = Conv {
            pool_spec: spec,
            kernel_fmt: KernelFormat::OIHW,
            group: 1,
            q_params: None,
        };
        let shape: TVec<usize> = [channels_out, channels_in]
            .into_iter()
            .chain(kernel)
            .collect();
        let weights = Tensor::from_shape(&shape, &values(channels_out * channels_in * taps, seed))?;
        let bias = Tensor::from_shape(&[channels_out], &values(channels_out, seed + 1))?;
        let w = model.add_const(format!("{name}.w"), weights)?;
        let b = model.add_const(format!("{name}.b"), bias)?;
        Ok(model.wire_node(name, conv, &[x, w, b])?[0])
    }

    /// tract's own strided convolutions against each tile by their
    /// windows: the stem's 7x7 with stride 2 and padding 3, 3x3 with
    /// "same" (more padding after than before) and no padding, batched
    /// and one image, odd sizes, and more output positions than a span
    /// (the second span starting within a row); refused with more input
    /// channels than [`PATCHES_CHANNELS`] or a dilation.
    #[test]
    fn matches_tract_strided_conv() -> TractResult<()> {
        let explicit = |p: usize| PaddingSpec::Explicit(tvec![p, p], tvec![p, p]);
        let cases = [
            (
                DataFormat::NCHW,
                &[1, 3, 20, 22][..],
                9,
                7,
                explicit(3),
                1,
                true,
            ),
            (
                DataFormat::NCHW,
                &[2, 3, 13, 9],
                8,
                3,
                PaddingSpec::SameUpper,
                1,
                true,
            ),
            (
                DataFormat::CHW,
                &[4, 12, 17],
                5,
                3,
                PaddingSpec::Valid,
                1,
                true,
            ),
            (
                DataFormat::NCHW,
                &[1, 3, 70, 40],
                16,
                7,
                explicit(3),
                1,
                true,
            ),
            (
                DataFormat::NCHW,
                &[1, 5, 20, 22],
                8,
                3,
                explicit(1),
                1,
                false,
            ),
            (
                DataFormat::NCHW,
                &[1, 3, 20, 22],
                8,
                3,
                explicit(2),
                2,
                false,
            ),
        ];
        for (format, shape, channels_out, kernel, padding, dilation, replaced) in cases {
            let case = format!("{shape:?} to {channels_out}, {kernel}x{kernel}, {padding:?}");
            let (model, x) = tract_conv(format, shape, channels_out, kernel, 2, padding, dilation)?;
            let node = &model.nodes()[3];
            let conv = node.op_as::<Conv>().context("a Conv")?;
            let ours = DirectConv::replacing_conv(&model, node, conv);
            assert_eq!(ours.is_some(), replaced, "{case}");
            if let Some(ours) = ours {
                matches_every_tile(&ours, model, &x, &case)?;
            }
        }
        Ok(())
    }

    /// `ours` on `x` by every tile this CPU has against tract's optimised
    /// `model` (one input).
    fn matches_every_tile(
        ours: &DirectConv,
        model: TypedModel,
        x: &Tensor,
        case: &str,
    ) -> TractResult<()> {
        let tract = model.into_optimized()?.into_runnable()?;
        let expected = tract.run(tvec![x.clone().into_tvalue()])?;
        for kernel in tile_kernels() {
            let tile = kernel.tile;
            let got = ours.run_on(&[x], kernel)?;
            assert_close(&got, &expected[0], 1e-4, &format!("{case}, tile {tile}"))?;
        }
        Ok(())
    }

    /// tract's own convolution (optimised, its im2col product) against
    /// each tile on sizes that are no multiple of the tiles or blocks,
    /// every dilation of the RGB extractor (4 by phases where the image
    /// is multiples of 4, with tiles within and across rows of phases'
    /// positions), batched and one image,
    /// explicit and "same" padding, input channels in one, two and three
    /// chunks.
    #[test]
    fn matches_tract_conv() -> TractResult<()> {
        let cases: &[(DataFormat, &[usize], usize, usize)] = &[
            (DataFormat::NCHW, &[1, 3, 5, 7], 4, 1),
            (DataFormat::NCHW, &[1, 5, 12, 12], 6, 2),
            (DataFormat::NCHW, &[1, 8, 12, 12], 8, 4),
            (DataFormat::NCHW, &[2, 7, 9, 13], 3, 1),
            (DataFormat::CHW, &[4, 17, 19], 9, 1),
            (DataFormat::NCHW, &[1, 2, 1, 1], 5, 1),
            (DataFormat::NCHW, &[1, 16, 24, 24], 16, 1),
            (DataFormat::NCHW, &[1, 70, 6, 7], 9, 2),
            (DataFormat::NCHW, &[2, 130, 5, 5], 8, 1),
            (DataFormat::NCHW, &[1, 20, 24, 24], 9, 4),
            (DataFormat::NCHW, &[2, 6, 16, 20], 8, 4),
            (DataFormat::CHW, &[3, 8, 4], 5, 4),
        ];
        for &(format, shape, channels_out, dilation) in cases {
            for padding in [
                PaddingSpec::Explicit(tvec![dilation; 2], tvec![dilation; 2]),
                PaddingSpec::SameUpper,
            ] {
                let case = format!("{shape:?} to {channels_out}, dilation {dilation}, {padding:?}");
                let (model, x) = tract_conv(format, shape, channels_out, 3, 1, padding, dilation)?;
                let node = &model.nodes()[3];
                let conv = node.op_as::<Conv>().context("a Conv")?;
                let ours = DirectConv::replacing_conv(&model, node, conv).context(case.clone())?;
                matches_every_tile(&ours, model.clone(), &x, &case)?;
                // Bands of one tile and of a few (most ending within a row).
                for band in [1, 20_000] {
                    let banded = DirectConv {
                        band,
                        ..ours.clone()
                    };
                    matches_every_tile(
                        &banded,
                        model.clone(),
                        &x,
                        &format!("{case}, band {band}"),
                    )?;
                }
            }
        }
        Ok(())
    }
    /// Hand-derived masks: a 3x3 kernel, dilation 2, 4 rows of 5 (20
    /// positions in tiles of 8 against 28 with padded rows: masked), eight
    /// positions from 3 (columns 3 4 0 1 2 3 4 0): the left taps read
    /// nothing in columns 0 and 1, the right ones nothing in 3 and 4; with
    /// dilation 1 the padded rows (24 positions either way) and no masks;
    /// a 1x1 convolution of 10 positions, tiles of 8: the second tile's
    /// first two lanes only.
    #[test]
    fn masks_edge_columns_and_the_end() {
        let geometry = Geometry::new(4, 5, 3, 2, 8);
        assert_eq!(geometry.row, 5);
        assert_eq!(geometry.columns(3, 8), [0b0111_0011, 0xff, 0b1001_1100]);
        let padded = Geometry::new(4, 5, 3, 1, 8);
        assert_eq!(padded.row, 6);
        assert_eq!(padded.columns(3, 8), [u64::MAX; 3]);
        let row = Geometry::new(1, 10, 1, 0, 8);
        assert_eq!(row.columns(0, 8), [u64::MAX; 3]);
        assert_eq!(row.columns(8, 8), [0b11; 3]);
    }

    /// 12 x 12, dilation 4, tiles of two rows: the top row of taps reads
    /// the image from the fifth row, the bottom one up to the eighth; a
    /// tile of the last row and the tail past it skips the bottom row.
    #[test]
    fn skips_rows_of_taps_outside_the_image() {
        let geometry = Geometry::new(12, 12, 3, 4, 24);
        assert_eq!(geometry.row, 12);
        assert_eq!(geometry.taps_of(0, 24), 3..9);
        assert_eq!(geometry.taps_of(24, 24), 3..9);
        assert_eq!(geometry.taps_of(36, 24), 0..9);
        assert_eq!(geometry.taps_of(84, 24), 0..9);
        assert_eq!(geometry.taps_of(96, 24), 0..6);
        assert_eq!(geometry.taps_of(132, 24), 0..6);
        let small = Geometry::new(3, 12, 3, 4, 24);
        assert_eq!(small.taps_of(0, 24), 3..6);
        assert_eq!(Geometry::new(1, 10, 1, 0, 8).taps_of(8, 8), 0..1);
    }

    /// Hand-derived row masks: 4 rows of 5, dilation 2, eight positions
    /// from 3 (rows 0 0 1 1 1 1 1 2): the top taps read the image in row
    /// 2 only, the bottom ones in rows 0 and 1; a 1x1 convolution's all.
    #[test]
    fn masks_rows_outside_the_image() {
        let geometry = Geometry::new(4, 5, 3, 2, 8);
        assert_eq!(geometry.rows(3, 8), [0b1000_0000, 0xff, 0b0111_1111]);
        assert_eq!(Geometry::new(1, 10, 1, 0, 8).rows(0, 8), [u64::MAX; 3]);
    }

    /// Hand-derived phases: 8 x 12, dilation 4, is 2 x 3 positions of 16
    /// phases, each tap one position of phases away (16 values); the left
    /// taps read nothing for the first column of positions, the right
    /// ones for the last, each a whole vector; the plane holds a row of
    /// zero positions and one zero position, then pixel (4·Y + a, 4·X + b)
    /// at position (Y, X), phase 4·a + b, then zeros.
    #[test]
    fn lays_out_phases() {
        let geometry = Geometry::phases(8, 12, 48);
        assert_eq!(
            (geometry.width, geometry.height, geometry.positions),
            (3, 2, 96)
        );
        assert_eq!(geometry.offsets(), [0, 16, 32, 48, 64, 80, 96, 112, 128]);
        let [left, centre, right] = geometry.columns(0, 48);
        assert_eq!(
            (left, centre, right),
            (0xffff_ffff_0000, 0xffff_ffff_ffff, 0xffff_ffff)
        );
        assert_eq!(
            geometry.rows(48, 48),
            [0xffff_ffff_ffff, 0xffff_ffff_ffff, 0]
        );
        let pixels: Vec<f32> = (0..96).map(|i| i as f32).collect();
        let mut plane = vec![f32::NAN; geometry.plane];
        geometry.fill(&mut plane, &pixels);
        let first = 4 * 16;
        assert!(plane[..first]
            .iter()
            .chain(&plane[first + 96..])
            .all(|&v| v == 0.0));
        for (y, x) in (0..8).flat_map(|y| (0..12).map(move |x| (y, x))) {
            let at = first + (y / 4 * 3 + x / 4) * 16 + y % 4 * 4 + x % 4;
            assert_eq!(plane[at], (y * 12 + x) as f32, "pixel ({y}, {x})");
        }
    }

    /// Hand-derived: one channel of ones, weights of ones, bias 0.5: each
    /// output is 0.5 plus the number of its neighbours inside the image
    /// (itself included): 4 at the corners, 6 on the edges, 9 inside.
    #[test]
    fn counts_neighbours() -> TractResult<()> {
        let op = DirectConv::new(
            3,
            1,
            &[1.0; 9],
            &[0.5],
            (1, 1),
            Layout::Images { batched: false },
        )?;
        let x = Tensor::from_shape(&[1, 3, 4], &[1.0f32; 12])?;
        let expected = [4.5, 6.5, 6.5, 4.5, 6.5, 9.5, 9.5, 6.5, 4.5, 6.5, 6.5, 4.5];
        for kernel in tile_kernels() {
            let y = op.run_on(&[&x], kernel)?;
            assert_eq!(y.shape(), &[1, 3, 4]);
            assert_eq!(y.try_as_plain_ram()?.as_slice::<f32>()?, &expected);
        }
        Ok(())
    }

    /// Inputs of the wrong rank, channel count or length are refused with
    /// their shape named.
    #[test]
    fn refuses_other_inputs() -> TractResult<()> {
        let op = DirectConv::new(
            3,
            1,
            &[1.0; 18],
            &[0.0],
            (1, 2),
            Layout::Images { batched: true },
        )?;
        for shape in [&[1, 3, 4, 4][..], &[2, 4, 4]] {
            let x = Tensor::zero::<f32>(shape)?;
            let error = op.run(&x).err().context("refused")?.to_string();
            assert!(error.contains(&format!("{shape:?}")), "{error}");
        }
        let rows = Layout::Channels {
            images: 1,
            output_shape: tvec![1, 5],
            input_channels_last: false,
            output_channels_last: false,
        };
        let op = DirectConv::new(1, 0, &[1.0; 2], &[0.0], (1, 2), rows)?;
        for shape in [&[3, 5][..], &[2, 4]] {
            let x = Tensor::zero::<f32>(shape)?;
            let error = op.run(&x).err().context("refused")?.to_string();
            assert!(error.contains(&format!("{shape:?}")), "{error}");
        }
        let images = Layout::Images { batched: true };
        assert!(DirectConv::new(3, 1, &[1.0; 17], &[0.0], (1, 2), images.clone()).is_err());
        assert!(DirectConv::new(1, 1, &[1.0; 2], &[0.0], (1, 2), images).is_err());
        Ok(())
    }

    /// Only 3x3 convolutions of stride 1 that keep the size, and 1x1 ones
    /// (the products tract's declutter makes of them, after its
    /// downsampling for a stride), are replaced, and the model's values
    /// stay tract's.
    #[test]
    fn replaces_only_what_it_computes() -> TractResult<()> {
        let same = |d: usize| PaddingSpec::Explicit(tvec![d, d], tvec![d, d]);
        let cases = [
            (3, 1, same(1), 1, true),
            (3, 1, same(2), 2, true),
            // Four channels: by its windows.
            (3, 2, same(1), 1, true),
            (1, 1, PaddingSpec::Valid, 1, true),
            (1, 2, PaddingSpec::Valid, 1, true),
            (3, 1, PaddingSpec::Valid, 1, false),
            (3, 1, same(1), 2, false),
        ];
        for (kernel, stride, padding, dilation, replaced) in cases {
            let case = format!("{kernel}x{kernel} stride {stride} {padding:?} dilation {dilation}");
            let (model, x) = tract_conv(
                DataFormat::NCHW,
                &[1, 4, 10, 10],
                8,
                kernel,
                stride,
                padding,
                dilation,
            )?;
            let expected = model.clone().into_optimized()?.into_runnable()?;
            let expected = expected.run(tvec![x.clone().into_tvalue()])?;
            let mut ours = model.into_decluttered()?;
            let changed = substitute_decluttered(&mut ours)?;
            assert_eq!(changed, usize::from(replaced && runs_here()), "{case}");
            // The bias is the kernel's: nothing after it.
            let last = ours.node(ours.outputs[0].node);
            assert_eq!(last.op_is::<DirectConv>(), changed == 1, "{case}: {last}");
            let got = ours.into_optimized()?.into_runnable()?;
            let got = got.run(tvec![x.into_tvalue()])?;
            assert_close(&got[0], &expected[0], 1e-4, &case)?;
        }
        Ok(())
    }

    /// tract's f32 product of an input with constant weights `[O, I]`,
    /// optimised, against the 1x1 convolution in its place, on the forms
    /// tract's declutter makes of 1x1 convolutions (a batch axis of 1 or
    /// none, one to three position axes, channels first or last in the
    /// input and in the output, in one or two chunks, positions in one or
    /// two spans, fewer than a tile, one); forms whose channels are
    /// between positions or whose positions change order are left to
    /// tract.
    #[test]
    fn replaces_products() -> TractResult<()> {
        let cases: &[(&str, &[usize], usize, bool)] = &[
            ("NIHW,OI->NOHW", &[1, 5, 7, 9], 6, true),
            ("IHW,OI->NOHW", &[16, 20, 8], 12, true),
            ("IH,OI->OH", &[40, 33], 9, true),
            ("NIH,OI->OH", &[1, 70, 30], 10, true),
            ("NIH,OI->NOH", &[1, 3, 1000], 17, true),
            ("HWI,OI->OHW", &[6, 5, 4], 8, true),
            ("NHaI,OI->OH", &[1, 37, 1, 20], 9, true),
            ("NHI,OI->NOH", &[1, 19, 70], 12, true),
            ("IH,OI->NHO", &[20, 37], 11, true),
            ("IHW,OI->HWO", &[4, 6, 5], 8, true),
            ("HWI,OI->HWO", &[7, 5, 3], 10, true),
            ("HI,OI->OH", &[1000, 20], 9, true),
            ("IH,OI->HO", &[20, 700], 9, true),
            ("NI,OI->NO", &[1, 256], 70, true),
            ("IH,OI->HO", &[20, 3], 10, true),
            ("HIW,OI->OHW", &[5, 4, 6], 8, false),
            ("IHW,OI->HOW", &[4, 6, 5], 8, false),
            ("HWI,OI->WHO", &[6, 5, 4], 8, false),
            ("IHW,OI->OWH", &[4, 6, 5], 8, false),
            // Batches: channels first per image, by spans and per
            // position; the images' axes first in both.
            ("NIH,OI->NOH", &[2, 4, 6], 8, true),
            ("NIH,OI->NOH", &[3, 20, 700], 9, true),
            ("NIHW,OI->NOHW", &[2, 5, 7, 9], 6, true),
            ("NMIH,OI->NMOH", &[2, 3, 20, 70], 9, true),
            ("NHI,OI->NOH", &[3, 70, 20], 12, true),
            ("NIH,OI->NHO", &[3, 20, 70], 11, true),
            ("NHI,OI->NHO", &[3, 70, 20], 12, true),
            ("NIH,OI->ONH", &[3, 20, 70], 11, false),
            ("NIH,OI->HNO", &[3, 20, 70], 11, false),
            ("INH,OI->NOH", &[20, 3, 70], 11, false),
        ];
        for &(expr, shape, channels_out, replaced) in cases {
            let axes: AxesMapping = expr.parse()?;
            let channels_in = shape[expr.find('I').context("I")?];
            let product = EinSum {
                axes,
                operating_dt: f32::datum_type(),
                q_params: None,
            };
            let weights = values(channels_out * channels_in, 4);
            let weights = Tensor::from_shape(&[channels_out, channels_in], &weights)?;
            let mut model = TypedModel::default();
            let x = model.add_source("x", f32::fact(shape))?;
            let w = model.add_const("w", weights)?;
            let y = model.wire_node("product", product, &[x, w])?;
            model.select_output_outlets(&y)?;
            let x = Tensor::from_shape(shape, &values(shape.iter().product(), 5))?;
            let expected = model.clone().into_optimized()?.into_runnable()?;
            let expected = expected.run(tvec![x.clone().into_tvalue()])?;
            let ours = replacing(&model, &model.nodes()[2]).map(|found| found.op);
            assert_eq!(ours.is_some(), replaced, "{expr} on {shape:?}");
            if let Some(ours) = ours {
                for kernel in tile_kernels() {
                    let tile = kernel.tile;
                    let got = ours.run_on(&[&x], kernel)?;
                    assert_close(
                        &got,
                        &expected[0],
                        1e-4,
                        &format!("{expr} on {shape:?}, tile {tile}"),
                    )?;
                }
            }
        }
        Ok(())
    }

    /// A ReLU after a 3x3 or a 1x1 convolution (tract's `Max` with a
    /// constant zero, after the bias) is taken into the kernel, with tract's
    /// values; a `Max` with another constant is left to tract.
    /// A 1x1 convolution over a `Concat` (the estimators' inputs), which
    /// tract's declutter makes one product per concatenated input and their
    /// sum: one convolution of the three inputs, by spans of tiles (9 x 9
    /// positions, a piece of more than a chunk of channels) and per
    /// position (2 x 3), every tile this CPU has.
    #[test]
    fn takes_the_sum_over_a_concat() -> TractResult<()> {
        let pieces = [40, 24, 70];
        for [height, width] in [[9, 9], [2, 3]] {
            let case = format!("{pieces:?} channels at {height} x {width}");
            let channels_in = pieces.iter().sum();
            let (mut model, _) = tract_conv(
                DataFormat::NCHW,
                &[1, channels_in, height, width],
                12,
                1,
                1,
                PaddingSpec::Valid,
                1,
            )?;
            let conv = model.outputs[0].node;
            let mut xs = tvec![];
            let mut sources = tvec![];
            for (k, &channels) in pieces.iter().enumerate() {
                let shape = [1, channels, height, width];
                sources.push(model.add_source(format!("x{k}"), f32::fact(shape))?);
                xs.push(Tensor::from_shape(
                    &shape,
                    &values(channels * height * width, k + 6),
                )?);
            }
            let concat = model.wire_node(
                "concat",
                tract_onnx::tract_core::ops::array::TypedConcat { axis: 1 },
                &sources,
            )?;
            model.add_edge(concat[0], InletId::new(conv, 0))?;
            let zero = model.add_const("zero", tensor4(&[[[[0.0f32]]]]))?;
            let relu = model.wire_node(
                "relu",
                tract_onnx::tract_core::ops::math::max(),
                &[model.outputs[0], zero],
            )?;
            model.select_output_outlets(&relu)?;
            model.set_input_outlets(&sources)?;
            let model = model.into_decluttered()?;
            let inputs: TVec<TValue> = xs.iter().map(|x| x.clone().into_tvalue()).collect();
            let expected = model.clone().into_optimized()?.into_runnable()?;
            let expected = expected.run(inputs.clone())?;
            // The chain's first product (on every target; substituted where
            // the tiles run).
            let first = model.nodes().iter().find(|node| node.op_is::<EinSum>());
            let found = replacing(&model, first.context("a product")?).context(case.clone())?;
            let op = found.op;
            assert_eq!(
                (op.pieces.as_slice(), op.activation, found.inputs.len()),
                (pieces.as_slice(), Activation::Relu, pieces.len()),
                "{case}"
            );
            let xs: TVec<&Tensor> = xs.iter().collect();
            for kernel in tile_kernels() {
                let tile = kernel.tile;
                let got = op.run_on(&xs, kernel)?;
                assert_close(&got, &expected[0], 1e-4, &format!("{case}, tile {tile}"))?;
            }
            let mut ours = model;
            let changed = substitute_decluttered(&mut ours)?;
            assert_eq!(changed, usize::from(runs_here()), "{case}");
            let last = ours.node(ours.outputs[0].node);
            assert_eq!(last.op_is::<DirectConv>(), runs_here(), "{case}: {last}");
            let got = ours.into_optimized()?.into_runnable()?.run(inputs)?;
            assert_close(&got[0], &expected[0], 1e-4, &case)?;
        }
        Ok(())
    }

    #[test]
    fn takes_the_relu() -> TractResult<()> {
        let same = PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]);
        let cases = [
            (3, same, 0.0, true),
            (1, PaddingSpec::Valid, 0.0, true),
            (
                3,
                PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]),
                0.5,
                false,
            ),
        ];
        for (kernel, padding, floor, taken) in cases {
            let case = format!("{kernel}x{kernel}, max with {floor}");
            let (mut model, x) =
                tract_conv(DataFormat::NCHW, &[1, 4, 10, 10], 8, kernel, 1, padding, 1)?;
            let conv = model.outputs[0];
            let floor = model.add_const("floor", tensor4(&[[[[floor as f32]]]]))?;
            let y = model.wire_node(
                "relu",
                tract_onnx::tract_core::ops::math::max(),
                &[conv, floor],
            )?;
            model.select_output_outlets(&y)?;
            let expected = model.clone().into_optimized()?.into_runnable()?;
            let expected = expected.run(tvec![x.clone().into_tvalue()])?;
            let mut ours = model.into_decluttered()?;
            let changed = substitute_decluttered(&mut ours)?;
            let last = ours.node(ours.outputs[0].node);
            let relu = last
                .op_as::<DirectConv>()
                .is_some_and(|op| op.activation == Activation::Relu);
            assert_eq!(relu, taken && changed == 1, "{case}: {last}");
            let got = ours.into_optimized()?.into_runnable()?;
            let got = got.run(tvec![x.into_tvalue()])?;
            assert_close(&got[0], &expected[0], 1e-4, &case)?;
        }
        Ok(())
    }

    /// The output plus another input, then a ReLU (a ResNet block's
    /// shortcut; the other terms of a split sum), is taken into the
    /// kernel (where this CPU has its tiles) with tract's values: 3x3
    /// with padding 1 and dilation 4
    /// (phases), the shortcut an input of its own, and 1x1 by spans and
    /// per position (5 positions) with a term of one value per channel and
    /// one of the output's shape, one image and a batch of three (a value
    /// per channel of each image); left to tract where the
    /// convolution's output is read elsewhere too (its own ReLU added to
    /// it), and where one value per channel is for every image of a batch
    /// (tract's broadcast).
    #[test]
    fn takes_an_added_input() -> TractResult<()> {
        let cases: [(usize, usize, &[usize], usize, bool); 11] = [
            (3, 1, &[1, 8, 10, 10], 8, true),
            (3, 4, &[1, 5, 12, 16], 8, true),
            (3, 1, &[2, 8, 10, 10], 8, true),
            (1, 1, &[1, 6, 1, 700], 12, false),
            (1, 1, &[1, 6, 1, 700], 12, true),
            (1, 1, &[1, 6, 1, 5], 12, false),
            (1, 1, &[1, 6, 1, 5], 12, true),
            (1, 1, &[3, 6, 1, 700], 12, false),
            (1, 1, &[3, 6, 1, 700], 12, true),
            (1, 1, &[3, 6, 1, 5], 12, false),
            (1, 1, &[3, 6, 1, 5], 12, true),
        ];
        for (kernel, dilation, shape, channels_out, same) in cases {
            let case =
                format!("{kernel}x{kernel} on {shape:?}, dilation {dilation}, same shape {same}");
            let pad = if kernel == 3 { dilation } else { 0 };
            let padding = PaddingSpec::Explicit(tvec![pad; 2], tvec![pad; 2]);
            let (mut model, x) = tract_conv(
                DataFormat::NCHW,
                shape,
                channels_out,
                kernel,
                1,
                padding,
                dilation,
            )?;
            let conv = model.outputs[0];
            let mut output: TVec<usize> = shape.into();
            output[1] = channels_out;
            let other: TVec<usize> = if same {
                output.clone()
            } else {
                tvec![shape[0], channels_out, 1, 1]
            };
            let count = other.iter().product();
            let b = Tensor::from_shape(&other, &values(count, 9))?;
            let shortcut = model.add_source("b", f32::fact(&other))?;
            let sum = model.wire_node(
                "add",
                tract_onnx::tract_core::ops::math::add(),
                &[conv, shortcut],
            )?;
            let zero = model.add_const("zero", tensor4(&[[[[0.0f32]]]]))?;
            let y = model.wire_node(
                "relu",
                tract_onnx::tract_core::ops::math::max(),
                &[sum[0], zero],
            )?;
            model.select_output_outlets(&y)?;
            let found = against_tract(model, tvec![x.clone().into_tvalue(), b.into_tvalue()])?;
            let last = found.model.node(found.model.outputs[0].node);
            let taken = last.op_as::<DirectConv>().is_some_and(|op| {
                op.activation == Activation::Relu
                    && op.added == Some(if same { Added::Same } else { Added::PerChannel })
            });
            // Where this CPU has the tiles.
            assert_eq!(taken, runs_here(), "{case}: {last}");
            assert_close(&found.ours, &found.tract, 1e-4, &case)?;
        }
        // One value per channel for each of three images: tract's.
        let (mut model, x) = tract_conv(
            DataFormat::NCHW,
            &[3, 6, 1, 700],
            12,
            1,
            1,
            PaddingSpec::Valid,
            1,
        )?;
        let conv = model.outputs[0];
        let b = Tensor::from_shape(&[1, 12, 1, 1], &values(12, 9))?;
        let term = model.add_source("b", f32::fact([1, 12, 1, 1]))?;
        let sum = model.wire_node(
            "add",
            tract_onnx::tract_core::ops::math::add(),
            &[conv, term],
        )?;
        model.select_output_outlets(&sum)?;
        let found = against_tract(model, tvec![x.into_tvalue(), b.into_tvalue()])?;
        let added = found.model.nodes().iter().any(|node| {
            node.op_as::<DirectConv>()
                .is_some_and(|op| op.added.is_some())
        });
        assert!(!added, "one value per channel for a batch");
        assert_close(
            &found.ours,
            &found.tract,
            1e-4,
            "one value per channel for a batch",
        )?;
        // The convolution plus its own ReLU: read twice.
        let padding = PaddingSpec::Explicit(tvec![1; 2], tvec![1; 2]);
        let (mut model, x) = tract_conv(DataFormat::NCHW, &[1, 4, 9, 9], 8, 3, 1, padding, 1)?;
        let conv = model.outputs[0];
        let zero = model.add_const("zero", tensor4(&[[[[0.0f32]]]]))?;
        let relu = model.wire_node(
            "relu",
            tract_onnx::tract_core::ops::math::max(),
            &[conv, zero],
        )?;
        let sum = model.wire_node(
            "add",
            tract_onnx::tract_core::ops::math::add(),
            &[conv, relu[0]],
        )?;
        model.select_output_outlets(&sum)?;
        let found = against_tract(model, tvec![x.into_tvalue()])?;
        let added = found.model.nodes().iter().any(|node| {
            node.op_as::<DirectConv>()
                .is_some_and(|op| op.added.is_some())
        });
        assert!(!added, "its own output");
        assert_close(&found.ours, &found.tract, 1e-4, "its own output")?;
        Ok(())
    }

    /// A max pool over the whole last axis after a 1x1 convolution, with
    /// its ReLU or without (PointNet++'s max over neighbours), is taken
    /// into the kernel with tract's values (where this CPU has the
    /// kernel's tiles), over one span and several, runs of 16 and 32 (by
    /// groups of 16 runs and one at a time) and of 20, one image and
    /// batches of two and three, a NaN last in the first
    /// run's input (never the maximum; 0 after the ReLU); left to tract
    /// where the positions are too few, where runs of K would straddle
    /// spans, or where the window is not the whole axis.
    /// Each convolution of an optimised model prefetches the weights of
    /// the one its plan runs next, the last none (three chained 3x3
    /// convolutions); the plan's values are tract's.
    #[test]
    fn links_each_convolution_to_the_next() -> TractResult<()> {
        if !runs_here() {
            return Ok(());
        }
        let shape = [1, 4, 8, 8];
        let mut model = TypedModel::default();
        let mut y = model.add_source("x", f32::fact(shape))?;
        for (i, (channels_in, channels_out)) in [(4, 6), (6, 8), (8, 4)].into_iter().enumerate() {
            let spec = PoolSpec::new(
                DataFormat::NCHW,
                tvec![3, 3],
                PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]),
                None,
                None,
                channels_in,
                channels_out,
            );
            y = wire_conv(&mut model, &format!("conv{i}"), y, spec, 2 * i + 1)?;
        }
        model.select_output_outlets(&[y])?;
        let x = Tensor::from_shape(&shape, &values(shape.iter().product(), 9))?;
        let expected = model.clone().into_optimized()?.into_runnable()?;
        let expected = expected.run(tvec![x.clone().into_tvalue()])?;
        let mut ours = model.into_decluttered()?;
        substitute_decluttered(&mut ours)?;
        let mut ours = ours.into_optimized()?;
        prefetch_next(&mut ours)?;
        let convs: Vec<&DirectConv> = ours
            .eval_order_opt_ram()?
            .into_iter()
            .filter_map(|id| ours.node(id).op_as::<DirectConv>())
            .collect();
        assert_eq!(convs.len(), 3);
        for pair in convs.windows(2) {
            let next = pair[0].next.as_ref().expect("a next convolution");
            assert!(Arc::ptr_eq(next, &pair[1].weights));
        }
        assert!(convs[2].next.is_none());
        let got = ours.into_runnable()?.run(tvec![x.into_tvalue()])?;
        assert_close(&got[0], &expected[0], 1e-4, "three convolutions")
    }

    #[test]
    fn takes_the_max_over_neighbours() -> TractResult<()> {
        let cases = [
            (1, 16, 32, 32, true),
            (1, 64, 16, 16, true),
            (1, 20, 20, 20, true),
            (3, 16, 32, 32, true),
            (2, 64, 16, 16, true),
            (1, 3, 8, 8, false),
            (1, 40, 20, 20, false),
            (1, 16, 32, 16, false),
        ];
        for ((n, m, k, window, taken), relu) in cases
            .into_iter()
            .flat_map(|case| [(case, true), (case, false)])
        {
            let case = format!("{n} x {m} x {k}, window {window}, ReLU {relu}");
            let (mut model, mut x) = tract_conv(
                DataFormat::NCHW,
                &[n, 4, m, k],
                8,
                1,
                1,
                PaddingSpec::Valid,
                1,
            )?;
            x.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?[k - 1] = f32::NAN;
            let conv = model.outputs[0];
            let zero = model.add_const("zero", tensor4(&[[[[0.0f32]]]]))?;
            let activated = if relu {
                model.wire_node(
                    "relu",
                    tract_onnx::tract_core::ops::math::max(),
                    &[conv, zero],
                )?
            } else {
                tvec![conv]
            };
            let spec = PoolSpec {
                data_format: DataFormat::NCHW,
                kernel_shape: tvec![1, window],
                padding: PaddingSpec::Valid,
                dilations: None,
                strides: Some(tvec![1, window]),
                input_channels: 8,
                output_channels: 8,
            };
            let y = model.wire_node("max", MaxPool::new(spec, None), &activated)?;
            model.select_output_outlets(&y)?;
            let expected = model.clone().into_optimized()?.into_runnable()?;
            let expected = expected.run(tvec![x.clone().into_tvalue()])?;
            let mut ours = model.into_decluttered()?;
            substitute_decluttered(&mut ours)?;
            let last = ours.node(ours.outputs[0].node);
            let pooled = last
                .op_as::<DirectConv>()
                .is_some_and(|op| op.pooled == Some(k));
            assert_eq!(pooled, taken && runs_here(), "{case}: {last}");
            let got = ours.into_optimized()?.into_runnable()?;
            let got = got.run(tvec![x.into_tvalue()])?;
            assert_close(&got[0], &expected[0], 1e-4, &case)?;
        }
        Ok(())
    }

    /// On two threads ([`on_two_threads`]) each convolution large enough
    /// runs in two halves ([`DirectConv::halves`]: one image's blocks of
    /// output channels, a batch's images, or an odd batch's images but
    /// the last, then the last one's blocks), with the values of one
    /// thread bit for bit: 3x3 of one image (eight blocks, four each) and
    /// 16 to 32 of a batch of three (one image each, then the third's
    /// four blocks, two each), dilation 4 (three blocks: two and one),
    /// 1x1 with a value per channel or a same-shape term (three blocks,
    /// the last of four channels), a max over runs of 16, and channels
    /// last out (not split).
    #[test]
    fn splits_across_two_threads() -> TractResult<()> {
        use super::super::on_two_threads;
        let images = || Layout::Images { batched: true };
        let channels = |shape: [usize; 3], last: bool| Layout::Channels {
            images: 1,
            output_shape: shape[..].into(),
            input_channels_last: false,
            output_channels_last: last,
        };
        // Side, dilation, channels out and in, layout, input shape.
        let one_by_one = |output: [usize; 3], last: bool| {
            (1, 0, (20, 256), channels(output, last), [1, 256, 1, 8192])
        };
        let convolutions = [
            (3, 1, (64, 64), images(), [1, 64, 32, 32]),
            (3, 1, (32, 16), images(), [3, 16, 24, 24]),
            (3, 4, (24, 256), images(), [1, 256, 32, 32]),
            one_by_one([1, 20, 8192], false),
            one_by_one([1, 20, 8192], false),
            one_by_one([1, 20, 512], false),
            one_by_one([1, 8192, 20], true),
        ];
        let added = [
            None,
            None,
            None,
            Some(Added::PerChannel),
            Some(Added::Same),
            None,
            None,
        ];
        for (k, ((side, dilation, (out, into), layout, shape), added)) in
            convolutions.into_iter().zip(added).enumerate()
        {
            let case = format!("{side}x{side}, dilation {dilation}, {into} to {out} on {shape:?}");
            let weights = values(out * into * side * side, 7);
            let mut op = DirectConv::new(
                side,
                dilation,
                &weights,
                &values(out, 8),
                (out, into),
                layout,
            )?;
            op.activation = Activation::Relu;
            op.added = added;
            op.pooled = (k == 5).then_some(16);
            let mut inputs = vec![Tensor::from_shape(
                &shape,
                &values(shape.iter().product(), 9),
            )?];
            let term = match added {
                Some(Added::Same) => Some(vec![1, out, 8192]),
                Some(Added::PerChannel) => Some(vec![1, out, 1]),
                None => None,
            };
            if let Some(term) = term {
                let count = term.iter().product();
                inputs.push(Tensor::from_shape(&term, &values(count, 10))?);
            }
            let inputs: Vec<&Tensor> = inputs.iter().collect();
            let one = op.run_pieces(&inputs)?;
            let both = on_two_threads(|| op.run_pieces(&inputs))?;
            assert_eq!(one, both, "{case}");
        }
        // Which halves: one image's blocks, a batch's images, an odd
        // batch's images in turn where the last one's blocks split (3x3,
        // 64 to 64 at 32 x 32), and two and one where they do not (16 to
        // 16 at 16 x 16).
        type Cut = (Range<usize>, Range<usize>);
        let cases: [(usize, usize, usize, bool, [Cut; 2]); 5] = [
            (64, 32, 1, false, [(0..1, 0..4), (0..1, 4..8)]),
            (64, 32, 2, false, [(0..1, 0..8), (1..2, 0..8)]),
            (64, 32, 3, true, [(0..2, 0..8), (2..3, 0..8)]),
            (64, 32, 5, true, [(0..4, 0..8), (4..5, 0..8)]),
            (16, 16, 3, false, [(0..2, 0..2), (2..3, 0..2)]),
        ];
        for (channels, side, count, in_turn, wanted) in cases {
            let case = format!("{count} images of {channels} channels at {side} x {side}");
            let op = DirectConv::new(
                3,
                1,
                &values(channels * channels * 9, 7),
                &values(channels, 8),
                (channels, channels),
                images(),
            )?;
            let per_image = channels * side * side;
            let xs = vec![0.0; count * per_image];
            let mut ys = vec![0.0; count * per_image];
            let pieces = [&xs[..]];
            let part = Part {
                xs: &pieces,
                all_images: count,
                images: 0..count,
                ys: &mut ys,
                added: None,
                blocks: 0..channels / BLOCK,
                height: side,
                width: side,
                next: &[],
            };
            let (a, b) = match op.halves(part) {
                Halves::Two(a, b) if !in_turn => (a, b),
                Halves::InTurn(a, b) if in_turn => (a, b),
                _ => bail!("{case}: not the halves wanted"),
            };
            let got = [a, b].map(|part| {
                let per_image = side * side * part.blocks.len() * BLOCK;
                assert_eq!(part.ys.len(), part.images.len() * per_image, "{case}");
                (part.images, part.blocks)
            });
            assert_eq!(got, wanted, "{case}");
        }
        Ok(())
    }

    /// A PReLU after a convolution as the export writes it (two clips:
    /// tract's `Max` and `Min` with zero, the second times the slope,
    /// their sum) is taken into the kernel with tract's values, NaN
    /// included; without the slope's product (a sum of both clips) it is
    /// left to tract.
    #[test]
    fn takes_the_prelu() -> TractResult<()> {
        use tract_onnx::tract_core::ops::math::{add, max, min, mul};
        for with_slope in [true, false] {
            let case = format!("slope: {with_slope}");
            let padding = PaddingSpec::Explicit(tvec![1, 1], tvec![1, 1]);
            let (mut model, x) =
                tract_conv(DataFormat::NCHW, &[1, 4, 10, 10], 8, 3, 1, padding, 1)?;
            let conv = model.outputs[0];
            let zero = model.add_const("zero", tensor4(&[[[[0.0f32]]]]))?;
            let slope = model.add_const("slope", tensor4(&[[[[0.25f32]]]]))?;
            let positive = model.wire_node("max", max(), &[conv, zero])?[0];
            let mut negative = model.wire_node("min", min(), &[conv, zero])?[0];
            if with_slope {
                negative = model.wire_node("mul", mul(), &[negative, slope])?[0];
            }
            let y = model.wire_node("add", add(), &[positive, negative])?;
            model.select_output_outlets(&y)?;
            let mut values = x.clone();
            values.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?[17] = f32::NAN;
            for x in [x, values] {
                let expected = model.clone().into_optimized()?.into_runnable()?;
                let expected = expected.run(tvec![x.clone().into_tvalue()])?;
                let mut ours = model.clone().into_decluttered()?;
                let changed = substitute_decluttered(&mut ours)?;
                let last = ours.node(ours.outputs[0].node);
                let prelu = last.op_as::<DirectConv>().map(|op| op.activation);
                let wanted =
                    (with_slope && changed == 1).then_some(Activation::PRelu { slope: 0.25 });
                assert_eq!(prelu, wanted, "{case}: {last}");
                let got = ours.into_optimized()?.into_runnable()?;
                let got = got.run(tvec![x.into_tvalue()])?;
                assert_close(&got[0], &expected[0], 1e-4, &case)?;
            }
        }
        Ok(())
    }
}
