//! f32 3x3 convolutions of stride 1 that keep the image's size, computed
//! directly on x86 instead of as tract's matrix product over patches:
//! [`Conv3x3`].
//!
//! tract 0.23 runs every such convolution of the RGB extractor (the
//! ResNet blocks but the strided ones, the dilated ones, the upsampling
//! blocks) as a product of the weights with patches it gathers panel by
//! panel (its lazy im2col): 3.1 ms for the edge graph's largest (32 to 32
//! channels at 96 x 96), where ONNX Runtime's direct convolution takes
//! 1.2. Here each input channel is copied once into a zero plane whose
//! rows are W + d long (d the dilation, also the padding on every side):
//! the d zeros after a row are the right padding of that row and the left
//! padding of the next, so every tap of the kernel is one fixed offset
//! into the plane. Output position q = y·(W + d) + x reads
//! `plane[q + ky·d·(W + d) + kx·d]` for tap (ky, kx). A tile of four
//! output channels by a run of positions is then, per input channel and
//! tap, four broadcast weights times unaligned vector loads of the plane,
//! all sums in registers; the d positions per row that fall in the
//! padding are computed and dropped when the rows are copied out.
//!
//! On aarch64 tract's float products stay: its int8 graphs are the ones
//! to ship there (docs/MODEL.md), and the portable tile here is slower
//! than tract's NEON kernels.

use std::cell::RefCell;
use std::sync::Arc;

use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::conv::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::nn::DataFormat;
use tract_onnx::tract_core::{as_op, op_as_typed_op, op_out_of_plan};

use super::constant_input;

/// Output channels per tile; the weights are stored by blocks of as many.
const BLOCK: usize = 8;

/// Taps of a 3x3 kernel.
const TAPS: usize = 9;

/// Input channels per pass over the positions: 64 channels' planes
/// around a tile and their weights stay in the core's caches.
const CHUNK: usize = 64;

/// A 3x3 convolution of f32 NCHW (or CHW) images, stride 1, one group,
/// padded by its dilation on every side (so the output has the input's
/// height and width), with a bias per output channel.
#[derive(Debug, Clone, PartialEq)]
pub struct Conv3x3 {
    /// Spacing of the kernel's taps, and the padding on every side.
    pub dilation: usize,
    pub channels_in: usize,
    pub channels_out: usize,
    /// Whether the images have a batch axis first (NCHW) or are one
    /// image (CHW).
    pub batched: bool,
    /// `[block][input channel][tap][BLOCK]`, zero past `channels_out`.
    weights: Arc<Vec<f32>>,
    /// One per output channel, zero past `channels_out`.
    bias: Arc<Vec<f32>>,
}

impl Eq for Conv3x3 {}

/// Where a tile reads and writes, for images of one size.
struct Geometry {
    width: usize,
    /// Row length in the planes and in the sums: width + dilation.
    row: usize,
    /// Positions computed per output channel: height · row, rounded up
    /// to whole tiles.
    positions: usize,
    /// Length of one input channel's plane.
    plane: usize,
    /// Offset of each tap from the position it sums into.
    taps: [usize; TAPS],
}

impl Geometry {
    fn new(height: usize, width: usize, dilation: usize, tile: usize) -> Geometry {
        let row = width + dilation;
        let positions = (height * row).div_ceil(tile) * tile;
        let mut taps = [0; TAPS];
        for (i, tap) in taps.iter_mut().enumerate() {
            *tap = (i / 3) * dilation * row + (i % 3) * dilation;
        }
        Geometry {
            width,
            row,
            positions,
            plane: positions + taps[TAPS - 1],
            taps,
        }
    }

    /// Writes one channel's `plane`: `pixels` (its rows of `width`) after
    /// `dilation` rows of zeros and the `dilation` zeros that pad row 0 on
    /// the left, each row followed by `dilation` zeros, zeros to the end.
    fn fill(&self, plane: &mut [f32], pixels: &[f32]) {
        let dilation = self.row - self.width;
        let first = (dilation + 1) * self.row - self.width;
        plane[..first].fill(0.0);
        let rows = plane[first..].chunks_exact_mut(self.row);
        let mut end = first;
        for (row, pixels) in rows.zip(pixels.chunks_exact(self.width)) {
            row[..self.width].copy_from_slice(pixels);
            row[self.width..].fill(0.0);
            end += self.row;
        }
        plane[end..].fill(0.0);
    }
}

/// One tile's kernel: the sums of `BLOCK` output channels (the block's
/// bias, or the sums already there, plus, over the planes' input channels
/// and every tap, weight times plane value) at `tile` positions from
/// `start`, into `sums` (`BLOCK` rows of `positions`).
#[derive(Clone, Copy)]
struct TileKernel {
    tile: usize,
    run: fn(&Tile),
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
    sums: *mut f32,
}

impl Conv3x3 {
    /// The convolution with OIHW `weights` (`channels_out` x `channels_in`
    /// x 3 x 3) and `bias` (one value per output channel, or one for all).
    pub fn new(
        dilation: usize,
        weights: &[f32],
        bias: &[f32],
        channels_out: usize,
        channels_in: usize,
        batched: bool,
    ) -> TractResult<Conv3x3> {
        ensure!(
            weights.len() == channels_out * channels_in * TAPS
                && (bias.len() == channels_out || bias.len() == 1)
                && dilation > 0,
            "Conv3x3: {} weights and {} biases for {channels_out} x {channels_in} x 3 x 3, dilation {dilation}",
            weights.len(),
            bias.len()
        );
        let blocks = channels_out.div_ceil(BLOCK);
        let mut packed = vec![0.0; blocks * channels_in * TAPS * BLOCK];
        for (o, kernel) in weights.chunks_exact(channels_in * TAPS).enumerate() {
            let block = o / BLOCK * channels_in * TAPS * BLOCK;
            for (i, w) in kernel.iter().enumerate() {
                packed[block + i * BLOCK + o % BLOCK] = *w;
            }
        }
        let mut padded_bias = vec![0.0; blocks * BLOCK];
        for (o, b) in padded_bias.iter_mut().take(channels_out).enumerate() {
            *b = if bias.len() == 1 { bias[0] } else { bias[o] };
        }
        Ok(Conv3x3 {
            dilation,
            channels_in,
            channels_out,
            batched,
            weights: Arc::new(packed),
            bias: Arc::new(padded_bias),
        })
    }

    /// The convolution for tract's `conv` at `node` of a decluttered
    /// `model`, if it is one this kernel computes and its weights and bias
    /// are constants.
    pub fn replacing(model: &TypedModel, node: &TypedNode, conv: &Conv) -> Option<Conv3x3> {
        let input = model.outlet_fact(*node.inputs.first()?).ok()?;
        let spec = &conv.pool_spec;
        let batched = match spec.data_format {
            DataFormat::NCHW => true,
            DataFormat::CHW => false,
            _ => return None,
        };
        let dilation = spec.dilation(0);
        let plain = conv.q_params.is_none()
            && conv.group == 1
            && conv.kernel_fmt == KernelFormat::OIHW
            && input.datum_type == f32::datum_type()
            && node.inputs.len() == 3
            && spec.kernel_shape.as_slice() == [3, 3]
            && spec.strides().iter().all(|&s| s == 1)
            && spec.dilations().iter().all(|&d| d == dilation);
        let shape = input.shape.as_concrete()?;
        let image = spec.data_format.shape(shape).ok()?;
        let keeps_size = spec
            .computed_padding(image.hw_dims())
            .iter()
            .all(|d| d.pad_before == dilation && d.pad_after == dilation);
        if !plain || !keeps_size {
            return None;
        }
        let (weight_shape, weights) = constant_input::<f32>(model, node, 1)?;
        let (_, bias) = constant_input::<f32>(model, node, 2)?;
        let [channels_out, channels_in, 3, 3] = weight_shape.as_slice() else {
            return None;
        };
        (*channels_in == *image.c()).then_some(())?;
        Conv3x3::new(
            dilation,
            &weights,
            &bias,
            *channels_out,
            *channels_in,
            batched,
        )
        .ok()
    }

    /// The convolution of `input` (NCHW or CHW as the op was made).
    pub fn run(&self, input: &Tensor) -> TractResult<Tensor> {
        self.run_with(input, tile_kernel())
    }

    fn run_with(&self, input: &Tensor, kernel: TileKernel) -> TractResult<Tensor> {
        let shape = input.shape();
        let (channels, height, width) = match (self.batched, shape) {
            (true, &[_, c, h, w]) | (false, &[c, h, w]) => (c, h, w),
            _ => bail!(
                "Conv3x3: input of shape {shape:?}, wanted {} with {} channels",
                if self.batched { "NCHW" } else { "CHW" },
                self.channels_in
            ),
        };
        ensure!(
            channels == self.channels_in && input.datum_type() == f32::datum_type(),
            "Conv3x3: input {:?} of {shape:?}, wanted f32 with {} channels",
            input.datum_type(),
            self.channels_in
        );
        let mut output_shape: TVec<usize> = shape.into();
        output_shape[shape.len() - 3] = self.channels_out;
        let image = channels * height * width;
        let output_image = self.channels_out * height * width;
        if image == 0 || output_image == 0 {
            return Tensor::zero::<f32>(&output_shape);
        }
        // SAFETY: f32 has no invalid bit patterns, and the rows copied out
        // below write every value of every channel of every image.
        let mut output = unsafe { Tensor::uninitialized::<f32>(&output_shape)? };
        let geometry = Geometry::new(height, width, self.dilation, kernel.tile);
        let xs = input.try_as_plain_ram()?;
        let xs = xs.as_slice::<f32>()?;
        let mut ys = output.try_as_plain_ram_mut()?;
        let ys = ys.as_slice_mut::<f32>()?;
        let per_block = self.channels_in * TAPS * BLOCK;
        let blocks = self.channels_out.div_ceil(BLOCK);
        SCRATCH.with_borrow_mut(|(planes, sums)| {
            let planes = grown(planes, channels * geometry.plane);
            let sums = grown(sums, blocks * BLOCK * geometry.positions);
            for (xs, ys) in xs
                .chunks_exact(image)
                .zip(ys.chunks_exact_mut(output_image))
            {
                for (xs, plane) in xs
                    .chunks_exact(height * width)
                    .zip(planes.chunks_exact_mut(geometry.plane))
                {
                    geometry.fill(plane, xs);
                }
                // By chunks of input channels, each tile's positions for
                // every block in turn: the chunk's planes around the tile
                // and its weights stay in cache.
                for first in (0..channels).step_by(CHUNK) {
                    let last = (first + CHUNK).min(channels);
                    let chunk = &planes[first * geometry.plane..last * geometry.plane];
                    for start in (0..geometry.positions).step_by(kernel.tile) {
                        for (block, sums) in sums
                            .chunks_exact_mut(BLOCK * geometry.positions)
                            .enumerate()
                        {
                            let weights = block * per_block;
                            (kernel.run)(&Tile {
                                weights: &self.weights
                                    [weights + first * TAPS * BLOCK..weights + last * TAPS * BLOCK],
                                bias: (first == 0)
                                    .then(|| &self.bias[block * BLOCK..(block + 1) * BLOCK]),
                                planes: chunk,
                                geometry: &geometry,
                                start,
                                sums: sums.as_mut_ptr(),
                            });
                        }
                    }
                }
                for (ys, sums) in ys
                    .chunks_exact_mut(height * width)
                    .zip(sums.chunks_exact(geometry.positions))
                {
                    for (ys, sums) in ys
                        .chunks_exact_mut(width)
                        .zip(sums.chunks_exact(geometry.row))
                    {
                        ys.copy_from_slice(&sums[..width]);
                    }
                }
            }
        });
        Ok(output)
    }
}

thread_local! {
    /// The planes and sums of the convolutions this thread runs, reused
    /// from one to the next (grown to the largest).
    static SCRATCH: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
}

/// The first `len` values of `buffer`, grown to hold them.
fn grown(buffer: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buffer.len() < len {
        buffer.resize(len, 0.0);
    }
    &mut buffer[..len]
}

/// Whether [`substitute_convolutions`](super::substitute_convolutions)
/// puts [`Conv3x3`] in tract's place on this CPU: x86-64 with AVX2 and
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
                run: |tile| {
                    // SAFETY: AVX-512F is present (checked above).
                    unsafe { x86::tile_avx512(tile) }
                },
            });
        }
        if runs_here() {
            kernels.push(TileKernel {
                tile: 3 * 8,
                run: |tile| {
                    // SAFETY: AVX2 and FMA are present (checked above).
                    unsafe { x86::tile_avx2(tile) }
                },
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
    run: portable_tile,
};

/// The reference tile, in plain Rust.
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
    for (plane, weights) in tile
        .planes
        .chunks_exact(geometry.plane)
        .zip(tile.weights.chunks_exact(TAPS * BLOCK))
    {
        for (tap, weights) in geometry.taps.iter().zip(weights.chunks_exact(BLOCK)) {
            let xs = &plane[tile.start + tap..tile.start + tap + PORTABLE_TILE];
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
    //! one unaligned load per vector for each input channel and tap.

    use super::{Tile, BLOCK, TAPS};
    use std::arch::x86_64::*;

    macro_rules! tile {
        ($name:ident, $feature:literal, $vector:ty, $lanes:literal, $channels:literal,
         $vectors:literal, $splat:ident, $load:ident, $fmadd:ident, $store:ident) => {
            /// The block's channels `$channels` at a time.
            ///
            /// # Safety
            /// The CPU has the target feature; `tile` is one of
            /// [`Conv3x3::run`](super::Conv3x3)'s (its planes and sums hold
            /// the tile's positions for every tap).
            #[target_feature(enable = $feature)]
            pub(super) unsafe fn $name(tile: &Tile) {
                let geometry = tile.geometry;
                let channels = tile.weights.len() / (TAPS * BLOCK);
                for first in (0..BLOCK).step_by($channels) {
                    // SAFETY: every plane holds `positions` plus the last
                    // tap's offset values, and the tile ends at or before
                    // `positions`; the weights hold TAPS · BLOCK per
                    // channel; the sums BLOCK rows of `positions`.
                    unsafe {
                        let row =
                            |o: usize| tile.sums.add((first + o) * geometry.positions + tile.start);
                        let mut sums: [[$vector; $vectors]; $channels] =
                            std::array::from_fn(|o| match tile.bias {
                                Some(bias) => [$splat(bias[first + o]); $vectors],
                                None => std::array::from_fn(|v| $load(row(o).add(v * $lanes))),
                            });
                        let mut w = tile.weights.as_ptr().add(first);
                        for channel in 0..channels {
                            let plane = tile
                                .planes
                                .as_ptr()
                                .add(channel * geometry.plane + tile.start);
                            for &tap in &geometry.taps {
                                let at = plane.add(tap);
                                let xs: [$vector; $vectors] =
                                    std::array::from_fn(|v| $load(at.add(v * $lanes)));
                                for (o, sums) in sums.iter_mut().enumerate() {
                                    let weight = $splat(*w.add(o));
                                    for (sum, x) in sums.iter_mut().zip(xs) {
                                        *sum = $fmadd(x, weight, *sum);
                                    }
                                }
                                w = w.add(BLOCK);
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
        "avx512f",
        __m512,
        16,
        8,
        3,
        _mm512_set1_ps,
        _mm512_loadu_ps,
        _mm512_fmadd_ps,
        _mm512_storeu_ps
    );
    tile!(
        tile_avx2,
        "avx2,fma",
        __m256,
        8,
        4,
        3,
        _mm256_set1_ps,
        _mm256_loadu_ps,
        _mm256_fmadd_ps,
        _mm256_storeu_ps
    );
}

impl Op for Conv3x3 {
    fn name(&self) -> StaticName {
        "Conv3x3".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{} to {} channels, dilation {}",
            self.channels_in, self.channels_out, self.dilation
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for Conv3x3 {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = inputs.first().context("Conv3x3: no input")?;
        Ok(tvec!(self.run(input)?.into_tvalue()))
    }
}

impl TypedOp for Conv3x3 {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let input = inputs.first().context("Conv3x3: no input")?;
        let mut shape = input.shape.clone();
        let channel_axis = shape
            .len()
            .checked_sub(3)
            .context("Conv3x3: input rank < 3")?;
        shape.set(channel_axis, self.channels_out.to_dim());
        Ok(tvec!(f32::fact(shape)))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernels::substitute_convolutions;
    use tract_onnx::tract_core::ops::cnn::{PaddingSpec, PoolSpec};

    /// Deterministic values in [-1, 1).
    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5 - 1.0)
            .collect()
    }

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
        let conv = Conv {
            pool_spec: spec,
            kernel_fmt: KernelFormat::OIHW,
            group: 1,
            q_params: None,
        };
        let weights = values(channels_out * channels_in * kernel * kernel, 1);
        let weights = Tensor::from_shape(&[channels_out, channels_in, kernel, kernel], &weights)?;
        let bias = Tensor::from_shape(&[channels_out], &values(channels_out, 2))?;
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(input))?;
        let w = model.add_const("w", weights)?;
        let b = model.add_const("b", bias)?;
        let y = model.wire_node("conv", conv, &[x, w, b])?;
        model.select_output_outlets(&y)?;
        let x = Tensor::from_shape(input, &values(input.iter().product(), 3))?;
        Ok((model, x))
    }

    fn assert_close(ours: &Tensor, tract: &Tensor, case: &str) -> TractResult<()> {
        assert_eq!(ours.shape(), tract.shape(), "{case}");
        let (ours, tract) = (ours.try_as_plain_ram()?, tract.try_as_plain_ram()?);
        let (ours, tract) = (ours.as_slice::<f32>()?, tract.as_slice::<f32>()?);
        for (i, (a, b)) in ours.iter().zip(tract).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4,
                "{case}: value {i}: {a} against tract's {b}"
            );
        }
        Ok(())
    }

    /// tract's own convolution (optimised, its im2col product) against
    /// each tile on sizes that are no multiple of the tiles or blocks,
    /// every dilation of the RGB extractor, batched and one image,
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
                let ours = Conv3x3::replacing(&model, node, conv).context(case.clone())?;
                let tract = model.into_optimized()?.into_runnable()?;
                let expected = tract.run(tvec![x.clone().into_tvalue()])?;
                for kernel in tile_kernels() {
                    let tile = kernel.tile;
                    let got = ours.run_with(&x, kernel)?;
                    assert_close(&got, &expected[0], &format!("{case}, tile {tile}"))?;
                }
            }
        }
        Ok(())
    }

    /// Hand-derived: one channel of ones, weights of ones, bias 0.5: each
    /// output is 0.5 plus the number of its neighbours inside the image
    /// (itself included): 4 at the corners, 6 on the edges, 9 inside.
    #[test]
    fn counts_neighbours() -> TractResult<()> {
        let op = Conv3x3::new(1, &[1.0; 9], &[0.5], 1, 1, false)?;
        let x = Tensor::from_shape(&[1, 3, 4], &[1.0f32; 12])?;
        let expected = [4.5, 6.5, 6.5, 4.5, 6.5, 9.5, 9.5, 6.5, 4.5, 6.5, 6.5, 4.5];
        for kernel in tile_kernels() {
            let y = op.run_with(&x, kernel)?;
            assert_eq!(y.shape(), &[1, 3, 4]);
            assert_eq!(y.try_as_plain_ram()?.as_slice::<f32>()?, &expected);
        }
        Ok(())
    }

    /// Inputs of the wrong rank or channel count are refused with their
    /// shape named.
    #[test]
    fn refuses_other_inputs() -> TractResult<()> {
        let op = Conv3x3::new(1, &[1.0; 18], &[0.0], 1, 2, true)?;
        for shape in [&[1, 3, 4, 4][..], &[2, 4, 4]] {
            let x = Tensor::zero::<f32>(shape)?;
            let error = op.run(&x).err().context("refused")?.to_string();
            assert!(error.contains(&format!("{shape:?}")), "{error}");
        }
        assert!(Conv3x3::new(1, &[1.0; 17], &[0.0], 1, 2, true).is_err());
        Ok(())
    }

    /// Only 3x3 convolutions of stride 1 that keep the size are replaced,
    /// and the model's values stay tract's.
    #[test]
    fn replaces_only_what_it_computes() -> TractResult<()> {
        let same = |d: usize| PaddingSpec::Explicit(tvec![d, d], tvec![d, d]);
        let cases = [
            (3, 1, same(1), 1, true),
            (3, 1, same(2), 2, true),
            (3, 2, same(1), 1, false),
            (1, 1, PaddingSpec::Valid, 1, false),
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
            let changed = substitute_convolutions(&mut ours)?;
            assert_eq!(changed, usize::from(replaced && runs_here()), "{case}");
            let got = ours.into_optimized()?.into_runnable()?;
            let got = got.run(tvec![x.into_tvalue()])?;
            assert_close(&got[0], &expected[0], &case)?;
        }
        Ok(())
    }
}
