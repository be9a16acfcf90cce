//! The tiles in AVX-512 (eight channels by three vectors of 16
//! positions) and AVX2 (four channels by two vectors of 8, twice): 24
//! and 8 sums in registers, one broadcast weight per channel and one
//! unaligned load per vector for each input channel and tap, the taps
//! left and right of the centre and the lanes past a 1x1 convolution's
//! positions masked (zeroing masked loads, which read nothing in the
//! masked lanes). AVX2 has 16 vector registers: a tile of three vectors
//! (12 sums, 3 loads and the weight) took every one, and the compiler
//! spilled sums to the stack in the inner loop; two vectors leave five
//! free, and the eight sums are as many as two FMA units' latency asks.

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
     $vectors:literal, [$(($read_from:literal, $read_to:literal)),*], $splat:ident, $load:ident, $fmadd:ident, $store:ident,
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
                    let lanes = |bits: u64, v: usize| (bits >> (v * $lanes)) & ((1 << $lanes) - 1);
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
                            // One arm per run of the tile's vectors a
                            // tap can read (every nonempty one).
                            match (read.start, read.end) {
                                $(
                                    ($read_from, $read_to) => {
                                        by_channels!($read_from, $read_to, tap, offset);
                                    }
                                )*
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
                            for (t, &offset) in geometry.offsets[taps.clone()].iter().enumerate() {
                                let at = plane.add(offset);
                                let column = column_of(taps.start + t, TAPS);
                                let xs: [$vector; $vectors] =
                                    std::array::from_fn(|v| load(column, v, at.add(v * $lanes)));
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
    [(0, 3), (0, 2), (1, 3), (0, 1), (1, 2), (2, 3)],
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
    2,
    [(0, 2), (0, 1), (1, 2)],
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
