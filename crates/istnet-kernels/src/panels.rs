//! The `PackedI8K4` panels of tract's int8 dot-product kernels, written
//! in place of tract's own writers: [`PatchesK4`] for `Im2col` (the
//! patches of a quantized 2-D convolution), [`PackK4`] for
//! `OptMatMulPack` (the activations of a quantized 1x1 convolution or
//! matrix product).
//!
//! tract's int8 kernels (SDOT on aarch64, VNNI and AMX on x86) read their
//! activations in `PackedI8K4` panels: for each group of four rows of the
//! k x mn matrix (for a convolution, rows are input channel × kernel tap,
//! columns output pixels), the four values of one column side by side,
//! `r` columns per panel. tract writes that layout one byte at a time
//! through strided writers (its `Im2col` alone is a third of the `chain`
//! recipe's aarch64 instructions); here four rows are taken whole (input
//! slices, or for patches copied with the padding filled around them) and
//! each panel's block written from them with vector loads and one
//! interleaving store ([`PanelWriter`]).

use std::ops::Range;

use tract_linalg::mmm::{
    EagerPackedInput, MMMInputFormat, MMMInputValue, PackedExoticFact, PackedMatrixStorage,
};
use tract_linalg::pack::PackedI8K4;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::conv::Im2Col;
use tract_onnx::tract_core::ops::cnn::PoolSpec;
use tract_onnx::tract_core::ops::matmul::pack::{DynPackedExoticFact, OptMatMulPack};
use tract_onnx::tract_core::{as_op, op_as_typed_op, op_out_of_plan};

use super::in_halves;
#[cfg(target_arch = "x86_64")]
use super::{at_once, on_two, SPLIT_VALUES};
use crate::Isa;

/// Where the taps of one 2-D convolution read its input, for one input
/// shape: channels × rows × columns, any axis order, batched or not.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub(crate) struct Geometry {
    pub(crate) batches: usize,
    pub(crate) channels: usize,
    /// Input rows and columns.
    pub(crate) input: [usize; 2],
    /// Output rows and columns.
    pub(crate) output: [usize; 2],
    pub(crate) kernel: [usize; 2],
    pub(crate) strides: [usize; 2],
    pub(crate) dilations: [usize; 2],
    /// Padding before the first row and column.
    pub(crate) padding: [usize; 2],
    /// Element strides of the input: batch, channel, row, column.
    pub(crate) batch_stride: usize,
    pub(crate) channel_stride: usize,
    pub(crate) input_strides: [usize; 2],
}

impl Geometry {
    /// The geometry of a convolution with `spec` and `group` groups on an
    /// input of `shape`, if it is a 2-D convolution with one group.
    fn of(spec: &PoolSpec, group: usize, shape: &[usize]) -> Option<Geometry> {
        if group != 1 || spec.kernel_shape.len() != 2 {
            return None;
        }
        let data = spec
            .data_format
            .shape(shape.iter().copied().collect::<TVec<_>>())
            .ok()?;
        let hw = data.hw_dims();
        let padding = spec.computed_padding(hw);
        let pair = |v: &[usize]| [v[0], v[1]];
        Some(Geometry {
            batches: data.n().copied().unwrap_or(1),
            channels: *data.c(),
            input: pair(hw),
            output: [padding[0].convoluted, padding[1].convoluted],
            kernel: pair(&spec.kernel_shape),
            strides: pair(&spec.strides()),
            dilations: pair(&spec.dilations()),
            padding: [padding[0].pad_before, padding[1].pad_before],
            batch_stride: data.n_stride().copied().unwrap_or(0),
            channel_stride: *data.c_stride(),
            input_strides: pair(data.hw_strides()),
        })
    }

    /// Rows of the im2col matrix: channels × taps.
    pub(crate) fn k(&self) -> usize {
        self.channels * self.kernel[0] * self.kernel[1]
    }

    /// Columns of the im2col matrix: output pixels.
    pub(crate) fn mn(&self) -> usize {
        self.output[0] * self.output[1]
    }

    /// Fails unless `input` holds every value this geometry reads, as
    /// `what` says.
    pub(crate) fn check(&self, input: &[u8], what: &str) -> TractResult<()> {
        let last = (self.batches.max(1) - 1) * self.batch_stride
            + (self.channels - 1) * self.channel_stride
            + (self.input[0] - 1) * self.input_strides[0]
            + (self.input[1] - 1) * self.input_strides[1];
        ensure!(
            last < input.len(),
            "{what}: input of {} bytes, geometry {self:?}",
            input.len()
        );
        Ok(())
    }

    /// Rows and columns of the input with its padding ([`Padded`]): the
    /// leading padding, the input, and as far as any tap of any output
    /// pixel reaches.
    fn padded_size(&self) -> [usize; 2] {
        std::array::from_fn(|a| {
            let reach = (self.output[a] - 1) * self.strides[a]
                + (self.kernel[a] - 1) * self.dilations[a]
                + 1;
            (self.padding[a] + self.input[a]).max(reach)
        })
    }
}

/// One batch of a convolution's input copied with its padding around it,
/// `slack` bytes before and after: output pixel (y, x)'s tap (ky, kx) of
/// channel c reads `slack + y·sy·width + x·sx` plus the tap's offset
/// `c·plane + ky·dy·width + kx·dx`, inside the copy for every pixel and
/// tap, so that a panel's pixels along one output row read one span
/// ([`tap_offsets`]).
struct Padded {
    bytes: Vec<u8>,
    width: usize,
    slack: usize,
}

impl Padded {
    /// Batch `batch` of `input` (checked to hold every value the
    /// geometry reads), `pad` around it; `bytes` reused.
    fn of(
        g: &Geometry,
        input: &[u8],
        batch: usize,
        pad: u8,
        slack: usize,
        bytes: Vec<u8>,
    ) -> Padded {
        let [height, width] = g.padded_size();
        let plane = height * width;
        let mut bytes = bytes;
        bytes.clear();
        bytes.resize(2 * slack + g.channels * plane, pad);
        let [row_stride, column_stride] = g.input_strides;
        let [top, left] = g.padding;
        for c in 0..g.channels {
            let base = batch * g.batch_stride + c * g.channel_stride;
            for y in 0..g.input[0] {
                let at = slack + c * plane + (top + y) * width + left;
                let out = &mut bytes[at..at + g.input[1]];
                let from = base + y * row_stride;
                if column_stride == 1 {
                    out.copy_from_slice(&input[from..from + g.input[1]]);
                } else {
                    let values = input[from..].iter().step_by(column_stride);
                    for (o, &v) in out.iter_mut().zip(values) {
                        *o = v;
                    }
                }
            }
        }
        Padded {
            bytes,
            width,
            slack,
        }
    }
}

/// Where row `row` of `g`'s im2col matrix (channel × tap) reads in its
/// [`Padded`] input, from where its output pixel's tap (0, 0) does.
fn tap_offsets(g: &Geometry) -> Vec<usize> {
    let [height, width] = g.padded_size();
    let [kh, kw] = g.kernel;
    let [dy, dx] = g.dilations;
    (0..g.k())
        .map(|row| {
            let (c, tap) = (row / (kh * kw), row % (kh * kw));
            c * height * width + (tap / kw) * dy * width + (tap % kw) * dx
        })
        .collect()
}

/// Runs of one panel's pixels along one output row that [`PanelReads`]
/// reads span by span; more are read pixel by pixel.
const MAX_RUNS: usize = 4;

/// How the `R` pixels of one panel read a row of the im2col matrix from
/// the padded input ([`Padded`]), at the row's tap offset.
enum PanelReads<const R: usize> {
    /// All `R` along one output row, one input column apart: the `R`
    /// bytes from here.
    Whole(usize),
    /// Runs along output rows, `step` (1 or 2) input columns apart: for
    /// each, the lanes it fills (0xFF) and where lane 0 would read (lane
    /// i reads `step·i` bytes on).
    Runs {
        step: usize,
        runs: TVec<([u8; R], usize)>,
    },
    /// Each pixel's own read; none past mn.
    Each([Option<usize>; R]),
}

impl<const R: usize> PanelReads<R> {
    /// The reads of panel `p` of `g`'s output pixels in `padded`
    /// (whose slack is at least 2R).
    fn of(g: &Geometry, padded: &Padded, p: usize) -> PanelReads<R> {
        let [sy, sx] = g.strides;
        let out_w = g.output[1];
        let at = |m: usize| padded.slack + (m / out_w) * sy * padded.width + (m % out_w) * sx;
        let first = p * R;
        let valid = (g.mn() - first).min(R);
        if sx <= 2 {
            let mut runs = TVec::new();
            let mut i = 0;
            while i < valid && runs.len() < MAX_RUNS {
                let m = first + i;
                let len = (out_w - m % out_w).min(valid - i);
                let mut lanes = [0u8; R];
                lanes[i..i + len].fill(0xFF);
                runs.push((lanes, at(m) - sx * i));
                i += len;
            }
            if i == valid {
                return match runs.as_slice() {
                    [(_, from)] if sx == 1 && valid == R => PanelReads::Whole(*from),
                    _ => PanelReads::Runs { step: sx, runs },
                };
            }
        }
        PanelReads::Each(std::array::from_fn(|i| (i < valid).then(|| at(first + i))))
    }

    /// The panel's blocks of the im2col rows that read at `offsets` (the
    /// largest `last`) into `panel`: the reads checked once against
    /// `padded`, then each block of four rows from one way of reading.
    fn write(
        &self,
        padded: &[u8],
        offsets: &[usize],
        last: usize,
        permutes: Option<&Permutes>,
        panel: &mut [u8],
    ) -> TractResult<()> {
        #[cfg(target_arch = "x86_64")]
        if let Some(plan) = permutes {
            if self.permuted(padded, plan, panel)? {
                return Ok(());
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        if let Some(&never) = permutes {
            match never {}
        }
        let end = match self {
            PanelReads::Whole(from) => from + R,
            PanelReads::Runs { step, runs } => {
                runs.iter().map(|r| r.1 + step * R).max().unwrap_or(0)
            }
            PanelReads::Each(reads) => reads.iter().flatten().map(|r| r + 1).max().unwrap_or(0),
        };
        ensure!(
            end + last <= padded.len(),
            "PatchesK4: reads to {} in a padded input of {} bytes",
            end + last,
            padded.len()
        );
        let span = |at: usize| -> [u8; R] { *padded[at..].first_chunk().unwrap_or(&[0; R]) };
        match self {
            PanelReads::Whole(from) => blocks(panel, offsets, |offset| span(from + offset)),
            PanelReads::Runs { step: 1, runs } => blocks(panel, offsets, |offset| {
                let mut row = [0u8; R];
                for (lanes, from) in runs {
                    let values = span(from + offset);
                    for ((b, v), lane) in row.iter_mut().zip(values).zip(lanes) {
                        *b |= v & lane;
                    }
                }
                row
            }),
            PanelReads::Runs { runs, .. } => blocks(panel, offsets, |offset| {
                let mut row = [0u8; R];
                for (lanes, from) in runs {
                    let at = from + offset;
                    let (pairs, _) = padded[at..at + 2 * R].as_chunks::<2>();
                    for ((b, pair), lane) in row.iter_mut().zip(pairs).zip(lanes) {
                        *b |= pair[0] & lane;
                    }
                }
                row
            }),
            PanelReads::Each(reads) => blocks::<R>(panel, offsets, |offset| {
                std::array::from_fn(|i| reads[i].map_or(0, |from| padded[from + offset]))
            }),
        }
        Ok(())
    }

    /// The panel's blocks as [`permute::write`] writes them, where the
    /// panel's pixels read in runs along output rows (else false,
    /// nothing written): the runs' reads checked against `padded`.
    #[cfg(target_arch = "x86_64")]
    fn permuted(&self, padded: &[u8], plan: &permute::Plan, panel: &mut [u8]) -> TractResult<bool> {
        let runs: TVec<(u64, usize)> = match self {
            PanelReads::Whole(from) => tvec![(u64::MAX, *from)],
            PanelReads::Runs { runs, .. } => runs
                .iter()
                .map(|(lanes, from)| (permute::block_lanes(lanes), *from))
                .collect(),
            PanelReads::Each(_) => return Ok(false),
        };
        let blocks = &plan.blocks;
        let end = runs.iter().map(|r| r.1).max().unwrap_or(0) + plan.reach;
        ensure!(
            end <= padded.len() && panel.len() >= 64 * blocks.len(),
            "PatchesK4: permuted reads to {end} in a padded input of {} bytes, \
             {} blocks in a panel of {} bytes",
            padded.len(),
            blocks.len(),
            panel.len()
        );
        // SAFETY: every load ends by `end` inside `padded`, every block
        // is stored inside `panel` (both checked above), and the plan
        // exists only where the CPU has AVX-512 VBMI (`Isa::avx512_vbmi`).
        unsafe { permute::write(padded, &runs, blocks, panel) };
        Ok(true)
    }
}

/// The blocks' byte permutes for panels of 16 pixels, where a
/// [`PatchesK4`] uses them (x86 with AVX-512 VBMI).
#[cfg(target_arch = "x86_64")]
type Permutes = permute::Plan;

/// No byte permutes off x86.
#[cfg(not(target_arch = "x86_64"))]
type Permutes = std::convert::Infallible;

/// The byte permutes of `g`'s blocks in panels of `format`, where `isa`
/// has them.
#[cfg(target_arch = "x86_64")]
fn permutes_of(g: &Geometry, format: &PackedI8K4, isa: Isa) -> Option<Permutes> {
    if !isa.avx512_vbmi() || format.r != 16 {
        return None;
    }
    permute::Plan::of(&tap_offsets(g), g.strides[1])
}

/// The byte permutes of `g`'s blocks: none off x86.
#[cfg(not(target_arch = "x86_64"))]
fn permutes_of(_: &Geometry, _: &PackedI8K4, _: Isa) -> Option<Permutes> {
    None
}

/// AVX-512 VBMI's way to write the blocks of a panel of 16 pixels that
/// read along output rows: each block of four im2col rows is, for each
/// run of the panel's pixels along one output row, one 64-byte load of
/// the padded input per window that the four rows' reads fall in (one
/// where the four taps are in one input row, up to four where they cross
/// rows or channels) and one masked byte permute of it into the block.
#[cfg(target_arch = "x86_64")]
mod permute {
    use std::arch::x86_64::*;

    use tract_onnx::tract_core::internal::*;

    /// Pixels per panel, bytes per block.
    const R: usize = 16;
    const BLOCK: usize = 4 * R;

    /// One block of four im2col rows.
    #[derive(Debug, Clone, PartialEq, Eq, Hash)]
    pub(super) struct BlockPermutes {
        /// Byte 4·i + j: where row j reads pixel i in its window.
        index: [u8; BLOCK],
        /// Each window: where it starts from a run's lane-0 read, and
        /// the block's bytes it fills.
        windows: TVec<(usize, u64)>,
    }

    /// Every block's permutes, and one past the last byte any of their
    /// loads reads from a run's lane-0 read.
    #[derive(Debug, Clone, PartialEq, Eq, Hash)]
    pub(super) struct Plan {
        pub(super) blocks: Vec<BlockPermutes>,
        pub(super) reach: usize,
    }

    impl Plan {
        /// The blocks of the im2col rows that read at `offsets` (from
        /// where a pixel's tap (0, 0) does), pixels `step` bytes apart;
        /// none where 16 pixels' reads span more than one load.
        pub(super) fn of(offsets: &[usize], step: usize) -> Option<Plan> {
            let room = (BLOCK - 1).checked_sub((R - 1) * step)?;
            let blocks = offsets.chunks(4).map(|rows| {
                let mut order: TVec<usize> = (0..rows.len()).collect();
                order.sort_by_key(|&j| rows[j]);
                let mut index = [0u8; BLOCK];
                let mut windows: TVec<(usize, u64)> = tvec![];
                for j in order {
                    let offset = rows[j];
                    let start = match windows.last() {
                        Some(&(start, _)) if offset - start <= room => start,
                        _ => offset,
                    };
                    let mut fills = 0u64;
                    for i in 0..R {
                        // At most `room` + 15·step < 64.
                        index[4 * i + j] = (offset - start + step * i) as u8;
                        fills |= 1 << (4 * i + j);
                    }
                    match windows.last_mut() {
                        Some(window) if window.0 == start => window.1 |= fills,
                        _ => windows.push((start, fills)),
                    }
                }
                BlockPermutes { index, windows }
            });
            let blocks: Vec<BlockPermutes> = blocks.collect();
            let windows = blocks.iter().flat_map(|b| &b.windows);
            let reach = windows.map(|w| w.0 + BLOCK).max().unwrap_or(0);
            Some(Plan { blocks, reach })
        }
    }

    /// A run's pixels (0xFF lanes) as the block's bytes they fill.
    pub(super) fn block_lanes(lanes: &[u8]) -> u64 {
        let pixels = lanes.iter().take(R).enumerate().filter(|(_, &l)| l != 0);
        pixels.fold(0, |bits, (i, _)| bits | 0xF << (4 * i))
    }

    /// Each block of `blocks` into its 64 bytes of `panel`: zeros, then
    /// for each run (the block bytes it fills, where its lane 0 reads in
    /// `padded`) and each window, one load and one masked permute.
    ///
    /// # Safety
    /// The CPU has AVX-512 VBMI; every run's read plus the blocks'
    /// [`Plan::reach`] is at most `padded.len()`, and `panel` holds 64
    /// bytes per block.
    #[target_feature(enable = "avx512f,avx512bw,avx512vbmi")]
    pub(super) unsafe fn write(
        padded: &[u8],
        runs: &[(u64, usize)],
        blocks: &[BlockPermutes],
        panel: &mut [u8],
    ) {
        for (b, block) in blocks.iter().enumerate() {
            // SAFETY: the caller's bounds: each load inside `padded`,
            // each store inside `panel`.
            unsafe {
                let index = _mm512_loadu_si512(block.index.as_ptr().cast());
                let mut bytes = _mm512_setzero_si512();
                for &(lanes, from) in runs {
                    for &(start, fills) in &block.windows {
                        let window = _mm512_loadu_si512(padded.as_ptr().add(from + start).cast());
                        bytes = _mm512_mask_permutexvar_epi8(bytes, lanes & fills, index, window);
                    }
                }
                _mm512_storeu_si512(panel.as_mut_ptr().add(BLOCK * b).cast(), bytes);
            }
        }
    }
}

/// `out[i] = span[2·i]` (`span` 2·len − 1 long): a stride-2
/// convolution's output row, in pairs the compiler deinterleaves in
/// vector registers (`ld2` on aarch64), where a step-by iterator copies a
/// byte at a time.
fn every_second(span: &[u8], out: &mut [u8]) {
    let (pairs, _) = span.as_chunks::<2>();
    for (o, pair) in out.iter_mut().zip(pairs) {
        *o = pair[0];
    }
    if let (Some(o), Some(&v)) = (out.get_mut(pairs.len()), span.get(2 * pairs.len())) {
        *o = v;
    }
}

/// The blocks of one panel from its rows, `row(offset)` for each im2col
/// row's offset (zeros past k).
#[inline(always)]
fn blocks<const R: usize>(panel: &mut [u8], offsets: &[usize], row: impl Fn(usize) -> [u8; R]) {
    for (block, offsets) in panel.chunks_exact_mut(4 * R).zip(offsets.chunks(4)) {
        let rows: [[u8; R]; 4] =
            std::array::from_fn(|i| offsets.get(i).map_or([0; R], |&o| row(o)));
        write_block(rows.each_ref(), block);
    }
}

/// Four rows of `mn` values (at least) into their block of `4·R` bytes
/// in each panel of `blocks` (`R` columns per panel): the four values of a
/// column side by side, as `PackedI8K4` lays them out. Each block is
/// written straight from the rows' `R` columns (vector loads and one
/// interleaving store, `st4` on aarch64); the last, partial panel from
/// copies padded with zeros (tract's padding columns).
fn interleave<const R: usize>(rows: [&[u8]; 4], mn: usize, blocks: &mut [u8], panel_len: usize) {
    let full = mn / R;
    let [a, b, c, d] = rows.map(|row| row[..full * R].as_chunks::<R>().0);
    for ((((block, a), b), c), d) in blocks.chunks_mut(panel_len).zip(a).zip(b).zip(c).zip(d) {
        write_block([a, b, c, d], block);
    }
    if let Some(block) = blocks.chunks_mut(panel_len).nth(full) {
        // Column by column (R is a constant): a copy of the row's tail
        // would call the C library's `memcpy` for a few bytes.
        let tail: [[u8; R]; 4] = rows.map(|row| {
            let row = &row[full * R..mn];
            std::array::from_fn(|i| row.get(i).copied().unwrap_or(0))
        });
        write_block(tail.each_ref(), block);
    }
}

/// One panel's block of four rows: column `i` of the four at `4·i`,
/// eight columns at a time ([`interleave_eight`]).
#[inline(always)]
pub(crate) fn write_block<const R: usize>(columns: [&[u8; R]; 4], block: &mut [u8]) {
    let (groups, rest) = block[..4 * R].as_chunks_mut::<32>();
    let [a, b, c, d] = columns.map(|column| column.as_chunks::<8>().0);
    for ((((out, a), b), c), d) in groups.iter_mut().zip(a).zip(b).zip(c).zip(d) {
        interleave_eight([a, b, c, d], out);
    }
    let done = 8 * groups.len();
    for (i, out) in rest.as_chunks_mut::<4>().0.iter_mut().enumerate() {
        *out = columns.map(|column| column[done + i]);
    }
}

/// Four rows of as many values as there are `matrices`, value d of each
/// into matrix d's word at `at`: eight matrices' words from one
/// interleaving ([`interleave_eight`]), the rest value by value.
fn spread_words(rows: [&[u8]; 4], at: usize, matrices: &mut [&mut [u8]]) {
    let (groups, rest) = matrices.as_chunks_mut::<8>();
    let chunks = rows.map(|row| row.as_chunks::<8>().0);
    let mut words = [0u8; 32];
    for (g, matrices) in groups.iter_mut().enumerate() {
        interleave_eight(chunks.map(|chunk| &chunk[g]), &mut words);
        for (matrix, word) in matrices.iter_mut().zip(words.as_chunks::<4>().0) {
            matrix[at..at + 4].copy_from_slice(word);
        }
    }
    let done = 8 * groups.len();
    for (d, matrix) in rest.iter_mut().enumerate() {
        let word = rows.map(|row| row[done + d]);
        matrix[at..at + 4].copy_from_slice(&word);
    }
}

/// Eight columns of four rows, the four values of each side by side: one
/// interleaving store (`st4`) on aarch64.
#[cfg(target_arch = "aarch64")]
#[inline(always)]
fn interleave_eight(rows: [&[u8; 8]; 4], out: &mut [u8; 32]) {
    use std::arch::aarch64::*;
    // SAFETY: NEON is part of every aarch64 target; each row holds the 8
    // bytes loaded, `out` the 32 stored.
    unsafe {
        let [a, b, c, d] = rows.map(|row| vld1_u8(row.as_ptr()));
        vst4_u8(out.as_mut_ptr(), uint8x8x4_t(a, b, c, d));
    }
}

/// Eight columns of four rows, the four values of each side by side:
/// byte then word unpacks (SSE2, part of every x86-64 target).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn interleave_eight(rows: [&[u8; 8]; 4], out: &mut [u8; 32]) {
    use std::arch::x86_64::*;
    // SAFETY: SSE2 is part of every x86-64 target; each row holds the 8
    // bytes loaded, `out` the 32 stored (unaligned accesses).
    unsafe {
        let [a, b, c, d] = rows.map(|row| _mm_loadl_epi64(row.as_ptr().cast()));
        let (ab, cd) = (_mm_unpacklo_epi8(a, b), _mm_unpacklo_epi8(c, d));
        let out = out.as_mut_ptr().cast::<__m128i>();
        _mm_storeu_si128(out, _mm_unpacklo_epi16(ab, cd));
        _mm_storeu_si128(out.add(1), _mm_unpackhi_epi16(ab, cd));
    }
}

/// Eight columns of four rows, the four values of each side by side.
#[cfg(not(any(target_arch = "aarch64", target_arch = "x86_64")))]
#[inline(always)]
fn interleave_eight(rows: [&[u8; 8]; 4], out: &mut [u8; 32]) {
    for (i, word) in out.as_chunks_mut::<4>().0.iter_mut().enumerate() {
        *word = rows.map(|row| row[i]);
    }
}

/// One `PackedI8K4` value under construction: `k` rows of `mn` columns,
/// written four rows at a time.
pub(crate) struct PanelWriter<'f> {
    format: &'f PackedI8K4,
    k: usize,
    mn: usize,
    panel_len: usize,
    /// The rows past k.
    zeros: Vec<u8>,
}

impl<'f> PanelWriter<'f> {
    pub(crate) fn new(format: &'f PackedI8K4, k: usize, mn: usize) -> PanelWriter<'f> {
        PanelWriter {
            format,
            k,
            mn,
            panel_len: format.single_panel_len(k),
            zeros: vec![0; mn],
        }
    }

    /// The bytes of one value: zeroed, or with `whole` (the caller calls
    /// [`write`](Self::write) for every block of four rows, which writes
    /// every byte) as the allocator leaves them.
    pub(crate) fn buffer(&self, whole: bool) -> TractResult<Tensor> {
        let len = self.format.len(self.k, self.mn);
        let align = self.format.alignment();
        if whole {
            // SAFETY: the caller writes every byte before the value is read.
            unsafe { Tensor::uninitialized_aligned::<u8>(&[len], align) }
        } else {
            Tensor::zero_aligned::<u8>(&[len], align)
        }
    }

    /// Rows `4·block .. 4·block + 4` (each at least mn long) into
    /// `packed` (from [`buffer`](Self::buffer)); `None` for the rows past
    /// k.
    fn write(&self, packed: &mut [u8], block: usize, rows: [Option<&[u8]>; 4]) -> TractResult<()> {
        let r = self.format.r;
        let rows = rows.map(|row| row.unwrap_or(&self.zeros));
        let (mn, blocks, len) = (self.mn, &mut packed[block * 4 * r..], self.panel_len);
        match r {
            4 => interleave::<4>(rows, mn, blocks, len),
            8 => interleave::<8>(rows, mn, blocks, len),
            16 => interleave::<16>(rows, mn, blocks, len),
            32 => interleave::<32>(rows, mn, blocks, len),
            _ => bail!("no PackedI8K4 interleave for panels of {r} columns"),
        }
        Ok(())
    }

    /// Columns per panel.
    pub(crate) fn columns(&self) -> usize {
        self.format.r
    }

    /// Where the four values of column `m` in rows `4·block ..` start.
    pub(crate) fn word(&self, m: usize, block: usize) -> usize {
        let r = self.format.r;
        (m / r) * self.panel_len + block * 4 * r + (m % r) * 4
    }

    /// `packed`, written, as the value tract's products read.
    pub(crate) fn value(&self, packed: Tensor) -> TractResult<Box<dyn MMMInputValue>> {
        Ok(Box::new(EagerPackedInput {
            fact: PackedExoticFact {
                format: Box::new(self.format.clone()),
                k: self.k,
                mn: self.mn.to_dim(),
            },
            packed: Arc::new(packed.into_blob()?),
            panel_bytes: self.panel_len,
            mn: self.mn,
        }))
    }
}

/// tract's `Im2col` of a 2-D convolution (one group, 8-bit input) that
/// writes `PackedI8K4` panels, for one input shape; the same bytes.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PatchesK4 {
    geometry: Geometry,
    format: PackedI8K4,
    /// The blocks' byte permutes, where this CPU has them (x86 with
    /// AVX-512 VBMI) and the panels are of 16 pixels along output rows
    /// at most four bytes apart.
    permutes: Option<Permutes>,
}

impl PatchesK4 {
    /// Where its taps read.
    #[cfg(target_arch = "x86_64")]
    pub(crate) fn geometry(&self) -> &Geometry {
        &self.geometry
    }

    /// The replacement for `im2col`, whose input is `input` and whose
    /// output is `output`, if it is one this kernel writes at `isa`.
    pub fn replacing(
        im2col: &Im2Col,
        input: &TypedFact,
        output: &TypedFact,
        isa: Isa,
    ) -> Option<PatchesK4> {
        let k4 = |format: &dyn MMMInputFormat| format.downcast_ref::<PackedI8K4>().cloned();
        PatchesK4::writing(im2col, input, output, k4, isa)
    }

    /// The same for an `im2col` that writes tract's plain int8 panels,
    /// writing `PackedI8K4` ones in their place where `isa` runs widened
    /// products ([`crate::product::retargeted`]): its readers must read
    /// those.
    pub(crate) fn retargeted(
        im2col: &Im2Col,
        input: &TypedFact,
        output: &TypedFact,
        isa: Isa,
    ) -> Option<PatchesK4> {
        let k4 = |format: &dyn MMMInputFormat| crate::product::retargeted(format, isa);
        PatchesK4::writing(im2col, input, output, k4, isa)
    }

    /// The kernel for `im2col`, writing the panels `k4` makes of its
    /// output's format.
    fn writing(
        im2col: &Im2Col,
        input: &TypedFact,
        output: &TypedFact,
        k4: impl Fn(&dyn MMMInputFormat) -> Option<PackedI8K4>,
        isa: Isa,
    ) -> Option<PatchesK4> {
        let packed = output.exotic_fact()?.downcast_ref::<PackedExoticFact>()?;
        let format = k4(&*packed.format)?;
        let shape = input.shape.as_concrete()?;
        let geometry = Geometry::of(&im2col.pool_spec, im2col.group, shape)?;
        (input.datum_type.size_of() == 1
            && geometry.k() == packed.k
            && packed.mn.to_usize().ok() == Some(geometry.mn())
            && geometry.mn() > 0)
            .then(|| PatchesK4 {
                permutes: permutes_of(&geometry, &format, isa),
                geometry,
                format,
            })
    }

    /// The packed patches of each batch of `input` (bytes in the input's
    /// layout), `pad` outside the input.
    pub fn run(&self, input: &[u8], pad: u8) -> TractResult<TVec<Box<dyn MMMInputValue>>> {
        let g = &self.geometry;
        let (k, mn) = (g.k(), g.mn());
        g.check(input, "PatchesK4")?;
        let writer = PanelWriter::new(&self.format, k, mn);
        // Room for a pixel's reads back to its run's lane 0 and for a
        // permute's 64-byte load past the last byte read.
        let slack = (2 * self.format.r).max(64);
        let offsets = tap_offsets(g);
        let mut bytes = Vec::new();
        let mut rows = Vec::new();
        let mut values: TVec<Box<dyn MMMInputValue>> = tvec!();
        for batch in 0..g.batches {
            let padded = Padded::of(g, input, batch, pad, slack, bytes);
            let mut packed = writer.buffer(true)?;
            if self.format.r <= 8 {
                self.write_rows(&padded, &offsets, &writer, packed.as_bytes_mut(), &mut rows)?;
                values.push(writer.value(packed)?);
                bytes = padded.bytes;
                continue;
            }
            let panel_len = self.format.single_panel_len(k);
            in_halves(packed.as_bytes_mut(), panel_len, |panels, out| {
                match self.format.r {
                    4 => self.write_panels::<4>(&padded, &offsets, panels, out),
                    8 => self.write_panels::<8>(&padded, &offsets, panels, out),
                    16 => self.write_panels::<16>(&padded, &offsets, panels, out),
                    32 => self.write_panels::<32>(&padded, &offsets, panels, out),
                    r => bail!("PatchesK4: no panels of {r} columns"),
                }
            })?;
            values.push(writer.value(packed)?);
            bytes = padded.bytes;
        }
        Ok(values)
    }

    /// Every panel of the patches of `padded` (whose im2col rows read at
    /// `offsets`) into `packed`, for panels of at most 8 columns (aarch64's,
    /// AVX2's): four im2col rows at a time into `rows` (each output row a
    /// copy from the padded image, or every second value of one for a
    /// stride of 2), then interleaved into every panel's block of them
    /// ([`PanelWriter::write`]: `st4` on aarch64). Per panel, as for wider
    /// ones, each 8-byte block would be reads and stores of its own.
    fn write_rows(
        &self,
        padded: &Padded,
        offsets: &[usize],
        writer: &PanelWriter,
        packed: &mut [u8],
        rows: &mut Vec<u8>,
    ) -> TractResult<()> {
        let g = &self.geometry;
        let (mn, [_, width], [sy, sx]) = (g.mn(), g.output, g.strides);
        rows.resize(4 * mn, 0);
        for (block, offsets) in offsets.chunks(4).enumerate() {
            for (row, &offset) in rows.chunks_exact_mut(mn).zip(offsets) {
                for (y, out) in row.chunks_exact_mut(width).enumerate() {
                    let from = padded.slack + y * sy * padded.width + offset;
                    let span = padded
                        .bytes
                        .get(from..from + (width - 1) * sx + 1)
                        .with_context(|| {
                            format!(
                                "PatchesK4: row {y} reads past the {} bytes of the padded input",
                                padded.bytes.len()
                            )
                        })?;
                    match sx {
                        1 => out.copy_from_slice(span),
                        2 => every_second(span, out),
                        _ => {
                            for (o, &v) in out.iter_mut().zip(span.iter().step_by(sx)) {
                                *o = v;
                            }
                        }
                    }
                }
            }
            let four =
                std::array::from_fn(|i| (i < offsets.len()).then(|| &rows[i * mn..(i + 1) * mn]));
            writer.write(packed, block, four)?;
        }
        Ok(())
    }

    /// Panels `panels` of the patches of `padded` (whose im2col rows read
    /// at `offsets`) into `out`, one after the other: each block of four
    /// rows from the panel's reads of them ([`PanelReads`]).
    fn write_panels<const R: usize>(
        &self,
        padded: &Padded,
        offsets: &[usize],
        panels: Range<usize>,
        out: &mut [u8],
    ) -> TractResult<()> {
        let panel_len = self.format.single_panel_len(self.geometry.k());
        let last = offsets.iter().copied().max().unwrap_or(0);
        let permutes = self.permutes.as_ref().filter(|_| R == 16);
        for (p, panel) in panels.zip(out.chunks_exact_mut(panel_len)) {
            let reads = PanelReads::<R>::of(&self.geometry, padded, p);
            reads.write(&padded.bytes, offsets, last, permutes, panel)?;
        }
        Ok(())
    }
}

impl Op for PatchesK4 {
    fn name(&self) -> StaticName {
        "PatchesK4".into()
    }

    op_as_typed_op!();
}

impl EvalOp for PatchesK4 {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = inputs.first().context("PatchesK4: no input")?;
        let pad = match inputs.get(1) {
            Some(pad) => *pad
                .try_as_plain_ram()?
                .as_bytes()
                .first()
                .context("PatchesK4: empty pad value")?,
            None => 0,
        };
        let values = self.run(input.try_as_plain_ram()?.as_bytes(), pad)?;
        let storage = PackedMatrixStorage::new_batched(&[self.geometry.batches, 1], values);
        Ok(tvec!(storage.into_tensor(input.datum_type()).into_tvalue()))
    }
}

impl TypedOp for PatchesK4 {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let input = inputs.first().context("PatchesK4: no input")?;
        let packed = PackedExoticFact {
            format: Box::new(self.format.clone()),
            k: self.geometry.k(),
            mn: self.geometry.mn().to_dim(),
        };
        Ok(tvec!(input
            .datum_type
            .fact([self.geometry.batches, 1])
            .with_exotic_fact(packed)))
    }

    as_op!();
}

/// tract's `OptMatMulPack` of an 8-bit operand into `PackedI8K4` panels
/// (the activations of a quantized 1x1 convolution or matrix product),
/// where the mn or the k axis is contiguous or the last axis is another
/// one, for one input shape; the same bytes. tract copies one byte at a
/// time (`PackedI8K4::pack_view`); here contiguous rows are interleaved
/// four at a time, contiguous columns copied four values at a time, and
/// matrices interleaved along the last axis spread eight at a time
/// ([`spread_words`]).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PackK4 {
    format: PackedI8K4,
    shape: TVec<usize>,
    k_axis: usize,
    mn_axis: usize,
    /// Whether contiguous columns are gathered a block at a time
    /// (AVX-512, 16-column panels, k a multiple of four).
    gathers: bool,
}

impl PackK4 {
    /// The replacement for `pack`, an `OptMatMulPack` whose input is
    /// `input` and whose output is `output`, if it is one this kernel
    /// writes. tract keeps the operator's axes to itself but states them
    /// in its description ("k axis: K, mn axis: M"); they must have the
    /// output's k and mn lengths and leave the output's shape.
    pub fn replacing(
        pack: &OptMatMulPack,
        input: &TypedFact,
        output: &TypedFact,
        isa: Isa,
    ) -> Option<PackK4> {
        let k4 = |format: &dyn MMMInputFormat| format.downcast_ref::<PackedI8K4>().cloned();
        PackK4::writing(pack, input, output, k4, isa)
    }

    /// The same for a `pack` into tract's plain int8 panels, writing
    /// `PackedI8K4` ones in their place where `isa` runs widened products
    /// ([`crate::product::retargeted`]): its readers must read those.
    pub(crate) fn retargeted(
        pack: &OptMatMulPack,
        input: &TypedFact,
        output: &TypedFact,
        isa: Isa,
    ) -> Option<PackK4> {
        let k4 = |format: &dyn MMMInputFormat| crate::product::retargeted(format, isa);
        PackK4::writing(pack, input, output, k4, isa)
    }

    /// The kernel for `pack`, writing the panels `k4` makes of its
    /// output's format.
    fn writing(
        pack: &OptMatMulPack,
        input: &TypedFact,
        output: &TypedFact,
        k4: impl Fn(&dyn MMMInputFormat) -> Option<PackedI8K4>,
        isa: Isa,
    ) -> Option<PackK4> {
        let packed = output
            .exotic_fact()?
            .downcast_ref::<DynPackedExoticFact>()?;
        let [format] = packed.packers.as_slice() else {
            return None;
        };
        let format = k4(&**format)?;
        let shape = input.shape.as_concrete()?;
        let (k, mn) = (packed.k.to_usize().ok()?, packed.mn.to_usize().ok()?);
        let (k_axis, mn_axis) = stated_axes(pack)?;
        let kernel = PackK4 {
            gathers: isa.avx512() && format.r == 16 && k.is_multiple_of(4),
            format,
            shape: shape.into(),
            k_axis,
            mn_axis,
        };
        let fits = k_axis != mn_axis
            && shape.get(k_axis) == Some(&k)
            && shape.get(mn_axis) == Some(&mn)
            && output.shape.as_concrete() == Some(&kernel.output_shape()[..]);
        // `run` reads contiguous rows or contiguous columns (the axes
        // after one of the two have length 1), or matrices interleaved
        // along the last axis. Elsewhere tract's copy is as fast as a
        // gather here would be.
        (input.datum_type.size_of() == 1
            && fits
            && k > 0
            && mn > 0
            && (kernel.contiguous(mn_axis)
                || kernel.contiguous(k_axis)
                || kernel.depth().is_some()))
        .then_some(kernel)
    }

    /// Whether the axes after `axis` all have length 1: its values are
    /// contiguous.
    fn contiguous(&self, axis: usize) -> bool {
        self.shape[axis + 1..].iter().all(|&d| d == 1)
    }

    /// The length of the last axis where it is neither k nor mn (and
    /// neither of those is contiguous): the matrices along it are
    /// interleaved, each column's k values that many bytes apart (tract
    /// batches PointNet++'s convolutions over the neighbours so).
    fn depth(&self) -> Option<usize> {
        let last = self.shape.len().checked_sub(1)?;
        (last != self.k_axis
            && last != self.mn_axis
            && !self.contiguous(self.k_axis)
            && !self.contiguous(self.mn_axis))
        .then_some(self.shape[last])
    }

    /// The panels of every k x mn matrix of `input` (bytes of a contiguous
    /// tensor of the shape this was made for), in the order of the other
    /// axes.
    pub fn run(&self, input: &[u8]) -> TractResult<TVec<Box<dyn MMMInputValue>>> {
        let len: usize = self.shape.iter().product();
        ensure!(
            input.len() == len,
            "PackK4: input of {} bytes for shape {:?}",
            input.len(),
            self.shape
        );
        let stride = |a: usize| self.shape[a + 1..].iter().product::<usize>();
        let (k, mn) = (self.shape[self.k_axis], self.shape[self.mn_axis]);
        let (k_stride, mn_stride) = (stride(self.k_axis), stride(self.mn_axis));
        let depth = self.depth();
        // The offset of every coordinate of the other axes (but an
        // interleaved last one), row-major: one matrix each (`depth`
        // matrices each), in the order of the output.
        let mut offsets = vec![0usize];
        let last = self.shape.len() - 1;
        for a in self.other_axes().filter(|&a| depth.is_none() || a != last) {
            offsets = offsets
                .iter()
                .flat_map(|&o| (0..self.shape[a]).map(move |i| o + i * stride(a)))
                .collect();
        }
        let writer = PanelWriter::new(&self.format, k, mn);
        let mut values: TVec<Box<dyn MMMInputValue>> = tvec!();
        if let Some(depth) = depth {
            let zeros = vec![0u8; depth];
            for base in offsets {
                let mut packed = (0..depth)
                    .map(|_| writer.buffer(false))
                    .collect::<TractResult<Vec<Tensor>>>()?;
                let mut bytes: Vec<&mut [u8]> =
                    packed.iter_mut().map(|p| p.as_bytes_mut()).collect();
                for m in 0..mn {
                    let column = base + m * mn_stride;
                    for block in 0..k.div_ceil(4) {
                        let rows = std::array::from_fn(|i| {
                            let row = 4 * block + i;
                            if row < k {
                                &input[column + row * k_stride..][..depth]
                            } else {
                                &zeros[..]
                            }
                        });
                        spread_words(rows, writer.word(m, block), &mut bytes);
                    }
                }
                for packed in packed {
                    values.push(writer.value(packed)?);
                }
            }
            return Ok(values);
        }
        #[cfg(target_arch = "x86_64")]
        if self.gathers && mn_stride != 1 {
            // Every matrix's panels, in two halves of the matrices at once
            // inside `on_two_threads` where they hold enough values.
            let mut buffers = offsets
                .iter()
                .map(|_| writer.buffer(true))
                .collect::<TractResult<Vec<Tensor>>>()?;
            let fill = |bases: &[usize], buffers: &mut [Tensor]| -> TractResult<()> {
                for (&base, packed) in bases.iter().zip(buffers) {
                    let bytes = packed.as_bytes_mut();
                    gather_columns(input, base, mn_stride, k, mn, bytes, &writer)?;
                }
                Ok(())
            };
            if on_two() && offsets.len() > 1 && offsets.len() * k * mn >= SPLIT_VALUES {
                let half = offsets.len() / 2;
                let (first, second) = buffers.split_at_mut(half);
                at_once(
                    || fill(&offsets[..half], first),
                    || fill(&offsets[half..], second),
                )?;
            } else {
                fill(&offsets, &mut buffers)?;
            }
            for packed in buffers {
                values.push(writer.value(packed)?);
            }
            return Ok(values);
        }
        for base in offsets {
            let mut packed = writer.buffer(mn_stride == 1)?;
            if mn_stride == 1 {
                // Each row is contiguous.
                for block in 0..k.div_ceil(4) {
                    let four = std::array::from_fn(|i| {
                        let row = 4 * block + i;
                        (row < k).then(|| &input[base + row * k_stride..][..mn])
                    });
                    writer.write(packed.as_bytes_mut(), block, four)?;
                }
            } else {
                // Each column's k values are contiguous: four at a time
                // straight into their place in the panels, one block
                // (4·r bytes) apart.
                let (bytes, step) = (packed.as_bytes_mut(), 4 * self.format.r);
                for m in 0..mn {
                    let (words, tail) = input[base + m * mn_stride..][..k].as_chunks::<4>();
                    let start = writer.word(m, 0);
                    let end = start + words.len() * step;
                    assert!(
                        end <= bytes.len() + step - 4,
                        "PackK4: column {m}'s words past the {} bytes of its panels",
                        bytes.len()
                    );
                    let first = bytes[start..].as_mut_ptr();
                    for (block, word) in words.iter().enumerate() {
                        // SAFETY: word `block` is the 4 bytes from
                        // `start + block · step`, which end at or before
                        // `end - step + 4`, within `bytes` (checked).
                        unsafe {
                            first
                                .add(block * step)
                                .cast::<[u8; 4]>()
                                .write_unaligned(*word)
                        };
                    }
                    if !tail.is_empty() {
                        bytes[end..end + tail.len()].copy_from_slice(tail);
                    }
                }
            }
            values.push(writer.value(packed)?);
        }
        Ok(values)
    }

    /// Whether this packs the k x mn matrices of an output of `shape`
    /// whose rows are along `k_axis` and columns along `mn_axis`.
    pub(crate) fn packs(&self, shape: &[usize], k_axis: usize, mn_axis: usize) -> bool {
        *self.shape == *shape && self.k_axis == k_axis && self.mn_axis == mn_axis
    }

    /// The panels' format.
    pub(crate) fn format(&self) -> &PackedI8K4 {
        &self.format
    }

    /// The panels of all matrices, `values` in the order of the other
    /// axes, as the tensor this operator outputs (of `datum_type`).
    pub(crate) fn output(
        &self,
        values: TVec<Box<dyn MMMInputValue>>,
        datum_type: DatumType,
    ) -> Tensor {
        PackedMatrixStorage::new_batched(&self.output_shape(), values).into_tensor(datum_type)
    }

    /// The input's axes other than k and mn, in order: the output's.
    fn other_axes(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.shape.len()).filter(|&a| a != self.k_axis && a != self.mn_axis)
    }

    fn output_shape(&self) -> TVec<usize> {
        self.other_axes().map(|a| self.shape[a]).collect()
    }
}

/// The k and mn axes `pack` states in its description (tract 0.23: "…
/// k axis: K, mn axis: M"); `None` if it says otherwise.
fn stated_axes(pack: &OptMatMulPack) -> Option<(usize, usize)> {
    let info = pack.info().ok()?;
    let (_, axes) = info.first()?.rsplit_once("k axis: ")?;
    let (k, mn) = axes.split_once(", mn axis: ")?;
    Some((k.trim().parse().ok()?, mn.trim().parse().ok()?))
}

/// The panels of one k x mn matrix whose columns are contiguous in
/// `input` (column m's k values from `base + m·stride`, k a multiple of
/// four) into `packed`, every byte: each block of 16 columns' four
/// values one masked 16-lane gather ([`gather_panels`]).
#[cfg(target_arch = "x86_64")]
fn gather_columns(
    input: &[u8],
    base: usize,
    stride: usize,
    k: usize,
    mn: usize,
    packed: &mut [u8],
    writer: &PanelWriter,
) -> TractResult<()> {
    let blocks = k / 4;
    let stride32 = i32::try_from(15 * stride).ok();
    ensure!(
        k.is_multiple_of(4)
            && writer.columns() == 16
            && writer.panel_len >= 64 * blocks
            && packed.len() >= mn.div_ceil(16) * writer.panel_len
            && (mn == 0 || base + (mn - 1) * stride + k <= input.len())
            && stride32.is_some(),
        "PackK4: {mn} columns of {k} values {stride} apart from {base} in {} bytes, \
         {} bytes of panels",
        input.len(),
        packed.len()
    );
    // SAFETY: the bounds `gather_panels` states, checked above; AVX-512F,
    // as `gathers` is set only at `avx512` and above.
    unsafe { gather_panels(input, base, stride, mn, blocks, packed, writer.panel_len) };
    Ok(())
}

/// [`gather_columns`]' panels: lane i of panel p's block b reads the 4
/// bytes at `base + (16p + i)·stride + 4b`, lanes past mn zeros. A whole
/// panel's blocks four at a time from one 16-byte load per column,
/// transposed in registers; the rest one masked gather a block.
///
/// # Safety
/// The CPU has AVX-512F; every valid lane's read is inside `input`,
/// `15·stride` fits an i32, each panel of `panel_len` bytes holds
/// `blocks` blocks of 64 and `packed` holds mn's panels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gather_panels(
    input: &[u8],
    base: usize,
    stride: usize,
    mn: usize,
    blocks: usize,
    packed: &mut [u8],
    panel_len: usize,
) {
    use std::arch::x86_64::*;
    let offsets = _mm512_mullo_epi32(
        _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15),
        _mm512_set1_epi32(stride as i32),
    );
    // After the transposition, word 4·(c % 4) + c / 4 is column c's.
    let order = _mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15);
    let panels = packed.chunks_exact_mut(panel_len).take(mn.div_ceil(16));
    for (p, panel) in panels.enumerate() {
        let valid = (mn - 16 * p).min(16);
        let lanes = ((1u32 << valid) - 1) as __mmask16;
        if panel.len() > 64 * blocks {
            panel[64 * blocks..].fill(0);
        }
        let quads = if valid == 16 { blocks / 4 } else { 0 };
        // SAFETY: the caller's bounds: lane i < valid reads inside
        // column 16p + i's values (a quad's 16 bytes, blocks 4q to
        // 4q + 3, are below its 4·blocks), each block stores inside the
        // panel.
        unsafe {
            let first = input.as_ptr().add(base + 16 * p * stride);
            let out = panel.as_mut_ptr();
            for quad in 0..quads {
                let at = first.add(16 * quad);
                // Register j: columns 4j to 4j + 3, a 128-bit lane each.
                let [a, b, c, d] = [0, 4, 8, 12].map(|c| four_columns(at, stride, c));
                let (ab_low, ab_high) = (_mm512_unpacklo_epi32(a, b), _mm512_unpackhi_epi32(a, b));
                let (cd_low, cd_high) = (_mm512_unpacklo_epi32(c, d), _mm512_unpackhi_epi32(c, d));
                let words = [
                    _mm512_unpacklo_epi64(ab_low, cd_low),
                    _mm512_unpackhi_epi64(ab_low, cd_low),
                    _mm512_unpacklo_epi64(ab_high, cd_high),
                    _mm512_unpackhi_epi64(ab_high, cd_high),
                ];
                for (w, word) in words.into_iter().enumerate() {
                    let block = out.add(64 * (4 * quad + w));
                    _mm512_storeu_si512(block.cast(), _mm512_permutexvar_epi32(order, word));
                }
            }
            for block in 4 * quads..blocks {
                let words = _mm512_mask_i32gather_epi32::<1>(
                    _mm512_setzero_si512(),
                    lanes,
                    offsets,
                    first.add(4 * block).cast(),
                );
                _mm512_storeu_si512(out.add(64 * block).cast(), words);
            }
        }
    }
}

/// The 16 bytes at `at` of columns `first` to `first + 3` (`stride`
/// bytes apart), one 128-bit lane each.
///
/// # Safety
/// The CPU has AVX-512F; the four reads lie inside one slice.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn four_columns(at: *const u8, stride: usize, first: usize) -> std::arch::x86_64::__m512i {
    use std::arch::x86_64::*;
    // SAFETY: the caller's.
    unsafe {
        let column = |c: usize| _mm_loadu_si128(at.add((first + c) * stride).cast());
        let v = _mm512_castsi128_si512(column(0));
        let v = _mm512_inserti32x4::<1>(v, column(1));
        let v = _mm512_inserti32x4::<2>(v, column(2));
        _mm512_inserti32x4::<3>(v, column(3))
    }
}

impl Op for PackK4 {
    fn name(&self) -> StaticName {
        "PackK4".into()
    }

    op_as_typed_op!();
}

impl EvalOp for PackK4 {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = inputs.first().context("PackK4: no input")?;
        let values = self.run(input.try_as_plain_ram()?.as_bytes())?;
        Ok(tvec!(self.output(values, input.datum_type()).into_tvalue()))
    }
}

impl TypedOp for PackK4 {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let input = inputs.first().context("PackK4: no input")?;
        let packed = DynPackedExoticFact {
            k: self.shape[self.k_axis].to_dim(),
            mn: self.shape[self.mn_axis].to_dim(),
            packers: vec![Box::new(self.format.clone())],
        };
        Ok(tvec!(input
            .datum_type
            .fact(self.output_shape())
            .with_exotic_fact(packed)))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::substitute;
    use crate::Isa;
    use tract_linalg::mmm::MatMatMul;
    use tract_onnx::tract_core::ops::cnn::PaddingSpec;
    use tract_onnx::tract_core::ops::einsum::EinSum;
    use tract_onnx::tract_core::ops::matmul::pack::OptMatMulPack;
    use tract_onnx::tract_core::ops::nn::DataFormat;

    /// One kernel of this build per panel width whose int8 activations are
    /// `PackedI8K4` panels (whether or not this CPU runs it: `Im2col` only
    /// reads its packing), with that packing's index.
    fn k4_kernels() -> Vec<(Box<dyn MatMatMul>, usize)> {
        let mut kernels: Vec<(Box<dyn MatMatMul>, usize)> = vec![];
        for routine in tract_linalg::mmm_routines::declared() {
            let kernel = (routine.make)();
            let packing = kernel
                .packings()
                .iter()
                .position(|(_, b)| b.is::<PackedI8K4>());
            if let Some(packing) = packing {
                let r = |k: &dyn MatMatMul, p: usize| {
                    k.packings()[p].1.downcast_ref::<PackedI8K4>().map(|f| f.r)
                };
                if kernels
                    .iter()
                    .all(|(k, p)| r(&**k, *p) != r(&*kernel, packing))
                {
                    kernels.push((kernel, packing));
                }
            }
        }
        kernels
    }

    fn spec(
        data_format: DataFormat,
        channels: usize,
        kernel: [usize; 2],
        padding: PaddingSpec,
        strides: [usize; 2],
        dilations: [usize; 2],
    ) -> PoolSpec {
        PoolSpec {
            data_format,
            kernel_shape: tvec![kernel[0], kernel[1]],
            padding,
            dilations: Some(tvec![dilations[0], dilations[1]]),
            strides: Some(tvec![strides[0], strides[1]]),
            input_channels: channels,
            output_channels: 4,
        }
    }

    /// The packed bytes of each value of an `Im2col`-like output.
    fn packed_bytes(t: &Tensor) -> TractResult<Vec<Vec<u8>>> {
        let storage = t.try_storage_as::<PackedMatrixStorage>()?;
        storage
            .values()
            .iter()
            .map(|v| {
                let v = v
                    .downcast_ref::<EagerPackedInput>()
                    .context("not eagerly packed")?;
                Ok(v.packed.as_bytes().to_vec())
            })
            .collect()
    }

    /// tract's own `Im2col`, for each `PackedI8K4` panel width this build
    /// has, against the substitute, byte for byte: padding (explicit,
    /// asymmetric, same), strides, dilations, rows past k (k not a multiple
    /// of 4), columns past mn, a non-zero pad value, i8 and u8, batched
    /// and not.
    #[test]
    fn substitute_matches_tract_im2col() -> TractResult<()> {
        let kernels = k4_kernels();
        assert!(!kernels.is_empty(), "no PackedI8K4 kernel in this build");
        let explicit = |b: usize, a: usize| PaddingSpec::Explicit(tvec![b, b], tvec![a, a]);
        let cases = [
            (
                tvec![2, 8, 7, 9],
                spec(DataFormat::NCHW, 8, [3, 3], explicit(1, 1), [1, 1], [1, 1]),
            ),
            (
                tvec![1, 3, 10, 11],
                spec(DataFormat::NCHW, 3, [7, 7], explicit(3, 3), [2, 2], [1, 1]),
            ),
            (
                tvec![1, 5, 12, 12],
                spec(DataFormat::NCHW, 5, [3, 3], explicit(4, 4), [1, 1], [4, 4]),
            ),
            (
                tvec![2, 4, 6, 5],
                spec(DataFormat::NCHW, 4, [3, 3], explicit(1, 1), [2, 2], [1, 1]),
            ),
            (
                tvec![1, 6, 5, 8],
                spec(
                    DataFormat::NCHW,
                    6,
                    [1, 3],
                    PaddingSpec::SameUpper,
                    [1, 1],
                    [1, 1],
                ),
            ),
            (
                tvec![3, 5, 6],
                spec(DataFormat::CHW, 3, [2, 3], explicit(0, 2), [1, 2], [1, 1]),
            ),
            (
                tvec![1, 6, 7, 3],
                spec(DataFormat::NHWC, 3, [3, 3], explicit(1, 1), [1, 1], [1, 1]),
            ),
            (
                tvec![1, 2, 4, 4],
                spec(
                    DataFormat::NCHW,
                    2,
                    [3, 3],
                    PaddingSpec::Valid,
                    [1, 1],
                    [1, 1],
                ),
            ),
            // The stem's 7x7: panels along one output row and across two.
            (
                tvec![1, 3, 40, 40],
                spec(DataFormat::NCHW, 3, [7, 7], explicit(3, 3), [2, 2], [1, 1]),
            ),
            (
                tvec![1, 8, 24, 26],
                spec(DataFormat::NCHW, 8, [3, 3], explicit(1, 1), [2, 2], [1, 1]),
            ),
            (
                tvec![1, 4, 16, 32],
                spec(DataFormat::NCHW, 4, [3, 3], explicit(1, 1), [1, 1], [1, 1]),
            ),
            (
                tvec![1, 6, 20, 33],
                spec(DataFormat::NCHW, 6, [3, 3], explicit(2, 2), [1, 1], [2, 2]),
            ),
            (
                tvec![1, 4, 13, 14],
                spec(DataFormat::NCHW, 4, [3, 3], explicit(1, 1), [3, 3], [1, 1]),
            ),
        ];
        let mut permuted = 0;
        for (kernel, packing) in &kernels {
            for ((shape, spec), isa) in cases
                .iter()
                .flat_map(|c| Isa::supported().into_iter().map(move |i| (c, i)))
            {
                for (dt, pad) in [(DatumType::I8, None), (DatumType::U8, Some(131u8))] {
                    let len: usize = shape.iter().product();
                    let bytes: Vec<u8> = (0..len).map(|i| (i * 37 + 11) as u8).collect();
                    let input = match dt {
                        DatumType::U8 => tensor1(&bytes),
                        _ => tensor1(&bytes.iter().map(|&b| b as i8).collect::<Vec<_>>()),
                    }
                    .into_shape(shape)?;
                    let channels = spec.input_channels;
                    let k = channels * spec.kernel_shape.iter().product::<usize>();
                    let full_shape = ShapeFact::from_dims(shape.iter().map(|&d| d.to_dim()));
                    let im2col =
                        Im2Col::new(spec.clone(), 1, k, &full_shape, kernel.clone(), *packing)?;
                    let mut model = TypedModel::default();
                    let mut inputs = tvec![model.add_source("x", dt.fact(shape))?];
                    if let Some(pad) = pad {
                        inputs.push(model.add_const("pad", tensor0(pad))?);
                    }
                    let out = model.wire_node("im2col", im2col, &inputs)?;
                    model.select_output_outlets(&out)?;
                    let want = model
                        .clone()
                        .into_runnable()?
                        .run(tvec!(input.clone().into()))?;
                    let what = format!("{} at {isa} on {shape:?} {dt:?} {spec:?}", kernel.name());
                    assert_eq!(substitute(&mut model, isa), 1, "{what}");
                    let patches = model.node(out[0].node).op_as::<PatchesK4>();
                    let patches = patches.with_context(|| format!("no PatchesK4: {what}"))?;
                    let r = patches.format.r;
                    let permutes = isa.avx512_vbmi() && r == 16;
                    assert_eq!(patches.permutes.is_some(), permutes, "{what}");
                    permuted += usize::from(permutes);
                    let got = model.into_runnable()?.run(tvec!(input.into()))?;
                    assert_eq!(got[0].shape(), want[0].shape(), "{what}");
                    assert_eq!(packed_bytes(&got[0])?, packed_bytes(&want[0])?, "{what}");
                }
            }
        }
        let vbmi = Isa::supported().iter().any(|isa| isa.avx512_vbmi());
        assert_eq!(permuted > 0, vbmi, "byte permutes where this CPU has them");
        Ok(())
    }

    /// A (1, 2) window over one channel of 2 x 2, in 8-column panels.
    fn two_by_two() -> TractResult<PatchesK4> {
        let valid = PaddingSpec::Valid;
        let spec = spec(DataFormat::NCHW, 1, [1, 2], valid, [1, 1], [1, 1]);
        let geometry = Geometry::of(&spec, 1, &[1, 1, 2, 2]).context("2-D geometry")?;
        Ok(PatchesK4 {
            geometry,
            format: PackedI8K4::new(8),
            permutes: None,
        })
    }

    /// Hand-derived: input [[1, 2], [3, 4]] under a (1, 2) window: two
    /// output pixels, im2col rows [1, 3] (left tap) and [2, 4] (right tap);
    /// in 8-column panels, column 0 is (1, 2, 0, 0), column 1 is (3, 4, 0,
    /// 0), everything else 0.
    #[test]
    fn packs_by_hand() -> TractResult<()> {
        let values = two_by_two()?.run(&[1, 2, 3, 4], 0)?;
        let packed = values[0]
            .downcast_ref::<EagerPackedInput>()
            .context("eagerly packed")?;
        let mut want = [0u8; 32];
        want[..8].copy_from_slice(&[1, 2, 0, 0, 3, 4, 0, 0]);
        assert_eq!(packed.packed.as_bytes(), &want);
        assert_eq!((packed.mn, packed.panel_bytes), (2, 32));
        Ok(())
    }

    /// Matrices interleaved along the last axis (tract's batches of
    /// PointNet++'s convolutions over the neighbours), each against
    /// tract's packing of that matrix alone: k before mn and after it, k
    /// and mn no multiples of 4 or of the panel width, depths of whole
    /// groups of eight, of none and of both; and the layouts this path
    /// leaves to the others.
    #[test]
    fn packs_interleaved_matrices() -> TractResult<()> {
        let cases = [
            ([2, 13, 21, 16], 1, 2),
            ([1, 21, 13, 19], 2, 1),
            ([3, 6, 9, 5], 1, 2),
            ([1, 32, 17, 32], 1, 2),
        ];
        for r in [8, 16] {
            for &(shape, k_axis, mn_axis) in &cases {
                let case = format!("{shape:?}, k axis {k_axis}, mn axis {mn_axis}, r {r}");
                let pack = PackK4 {
                    format: PackedI8K4::new(r),
                    shape: shape.into(),
                    k_axis,
                    mn_axis,
                    gathers: false,
                };
                let depth = pack.depth().context(case.clone())?;
                let n: usize = shape.iter().product();
                let input: Vec<u8> = (0..n).map(|i| ((i * 37 + 5) % 251) as u8).collect();
                let got = pack.run(&input)?;
                assert_eq!(got.len(), shape[0] * depth, "{case}");
                let (k, mn) = (shape[k_axis], shape[mn_axis]);
                for (value, (b, d)) in got
                    .iter()
                    .zip((0..shape[0]).flat_map(|b| (0..depth).map(move |d| (b, d))))
                {
                    let at = |row: usize, m: usize| {
                        let mut coords = [b, 0, 0, d];
                        (coords[k_axis], coords[mn_axis]) = (row, m);
                        coords
                            .iter()
                            .zip(&shape)
                            .fold(0, |o, (&c, &len)| o * len + c)
                    };
                    let matrix: Vec<i8> = (0..k * mn)
                        .map(|i| input[at(i / mn, i % mn)] as i8)
                        .collect();
                    let matrix = tensor1(&matrix).into_shape(&[k, mn])?;
                    let want = pack.format.pack_view(&matrix.view(), 0, 1)?;
                    let bytes = |v: &dyn MMMInputValue| {
                        v.downcast_ref::<EagerPackedInput>()
                            .map(|p| p.packed.as_bytes().to_vec())
                    };
                    assert_eq!(bytes(&**value), bytes(&*want), "{case}: matrix ({b}, {d})");
                }
            }
        }
        let leaves: [(&[usize], usize, usize); 3] = [
            (&[2, 13, 21, 1], 1, 2),
            (&[4, 9, 5], 1, 2),
            (&[4, 9, 5], 2, 1),
        ];
        for (shape, k_axis, mn_axis) in leaves {
            let pack = PackK4 {
                format: PackedI8K4::new(8),
                shape: shape.into(),
                k_axis,
                mn_axis,
                gathers: false,
            };
            assert_eq!(
                pack.depth(),
                None,
                "{shape:?}, k axis {k_axis}, mn axis {mn_axis}"
            );
        }
        Ok(())
    }

    #[test]
    fn refuses_a_short_input() -> TractResult<()> {
        let err = two_by_two()?
            .run(&[1, 2, 3], 0)
            .err()
            .context("a 3-byte input")?;
        assert!(err.to_string().contains("input of 3 bytes"), "{err}");
        Ok(())
    }

    /// tract's int8 matrix product (`EinSum` of i8 operands into i32,
    /// optimised: its operands packed by `OptMatMulPack`), with and
    /// without the substitute for the packs that write `PackedI8K4`:
    /// exactly the same products, through tract's own kernels, with the
    /// mn axis contiguous, the k axis contiguous, batch axes before and
    /// after (tract moves the latter first), k and mn not multiples of 4
    /// or of the panel width, and axes of equal lengths (k = mn, a batch
    /// axis as long as mn: the axes tract states decide).
    #[test]
    fn substitute_matches_tract_pack() -> TractResult<()> {
        let cases = [
            ("mk,kn->mn", tvec![24, 70], tvec![70, 37]),
            ("mk,nk->mn", tvec![16, 66], tvec![21, 66]),
            ("bmk,bkn->bmn", tvec![2, 9, 13], tvec![2, 13, 50]),
            ("mk,knb->mnb", tvec![8, 12], tvec![12, 40, 3]),
            ("km,kn->mn", tvec![70, 24], tvec![70, 37]),
            ("bkm,bkn->bmn", tvec![2, 13, 9], tvec![2, 13, 50]),
            ("km,nk->mn", tvec![5, 3], tvec![2, 5]),
            ("mk,kn->mn", tvec![24, 37], tvec![37, 37]),
            ("mk,nk->mn", tvec![20, 37], tvec![37, 37]),
            ("mk,bkn->bmn", tvec![16, 32], tvec![12, 32, 12]),
            // k contiguous, a multiple of four (gathered with AVX-512).
            ("mk,nk->mn", tvec![40, 64], tvec![37, 64]),
            ("bmk,bnk->bmn", tvec![2, 33, 32], tvec![2, 20, 32]),
            ("mbk,nk->bmn", tvec![21, 3, 16], tvec![24, 16]),
            // Enough matrices to pack in two halves on two threads.
            ("nsk,sok->son", tvec![128, 32, 32], tvec![32, 24, 32]),
        ];
        let mut replaced = 0;
        let levels = cases.iter().flat_map(|case| {
            Isa::supported()
                .into_iter()
                .map(move |isa| (case.clone(), isa))
        });
        for ((expr, a_shape, b_shape), isa) in levels {
            let bytes = |shape: &[usize], seed: usize| {
                let n: usize = shape.iter().product();
                let v: Vec<i8> = (0..n)
                    .map(|i| ((i * 37 + seed) % 255) as u8 as i8)
                    .collect();
                tensor1(&v).into_shape(shape)
            };
            let (a, b) = (bytes(&a_shape, 3)?, bytes(&b_shape, 11)?);
            let mut model = TypedModel::default();
            let x = model.add_source("a", i8::fact(&a_shape))?;
            let y = model.add_source("b", i8::fact(&b_shape))?;
            let op = EinSum::new(expr.parse()?, i32::datum_type());
            let out = model.wire_node("product", op, &[x, y])?;
            model.select_output_outlets(&out)?;
            let mut model = model.into_optimized()?;
            let k4_packs = |model: &TypedModel| {
                let k4 = |n: &&TypedNode| {
                    let fact = n.outputs[0].fact.exotic_fact();
                    let packed = fact.and_then(|f| f.downcast_ref::<DynPackedExoticFact>());
                    packed.is_some_and(|p| p.packers.iter().all(|f| f.is::<PackedI8K4>()))
                };
                let packs = model.nodes().iter().filter(|n| n.op_is::<OptMatMulPack>());
                packs.filter(k4).count()
            };
            let before = k4_packs(&model);
            let inputs = tvec!(a.into_tvalue(), b.into_tvalue());
            let want = model.clone().into_runnable()?.run(inputs.clone())?;
            let substituted = substitute(&mut model, isa);
            assert_eq!(
                substituted, before,
                "{expr} at {isa}: the PackedI8K4 packs, nothing else"
            );
            assert_eq!(
                k4_packs(&model),
                0,
                "{expr} at {isa}: every PackedI8K4 pack replaced"
            );
            let plan = model.into_runnable()?;
            let got = plan.run(inputs.clone())?;
            assert_eq!(got[0], want[0], "{expr} at {isa}");
            let got = crate::on_two_threads(|| plan.run(inputs))?;
            assert_eq!(got[0], want[0], "{expr} at {isa} on two threads");
            replaced += substituted;
        }
        // On a CPU without int8 dot-product kernels tract packs otherwise.
        if replaced == 0 {
            eprintln!("no PackedI8K4 pack in tract's plans on this CPU: nothing compared");
        }
        Ok(())
    }
}
