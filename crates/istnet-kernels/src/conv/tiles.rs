//! The tiles: what one tile reads and writes ([`Tile`]), the kernels
//! that sum it ([`TileKernel`]: AVX-512 and AVX2 in the `x86` module,
//! the portable one here), chosen by the plan's [`Isa`], and the max
//! over runs of activated sums.

use super::*;

/// One tile's kernel: the sums of `BLOCK` output channels (the block's
/// bias, or the sums already there, plus, over the planes' input channels
/// and every tap, weight times plane value, zero where the tap's column
/// mask is clear) at `tile` positions from `start`, into `sums` (`BLOCK`
/// rows of `positions`).
#[derive(Clone, Copy)]
pub(super) struct TileKernel {
    pub(super) tile: usize,
    /// Positions per vector of the tile.
    pub(super) lanes: usize,
    pub(super) run: fn(&Tile),
    /// [`DirectConv::run_part`] compiled for the tile's instructions.
    pub(super) convolve: fn(&DirectConv, Part<'_>, TileKernel) -> TractResult<()>,
    /// The max over each run of activated sums ([`max_of`]) of every
    /// channel of the [`Runs`], into `ys` (a channel's from the one
    /// before's plus `out_row`): whether it took them (not where it takes
    /// no such run length: those by [`max_of`]).
    pub(super) max_runs: fn(runs: Runs, ys: &mut [f32], out_row: usize, Activation) -> bool,
}

/// One span's sums for a max over runs: `channels` rows of `sums`, each
/// `row` after the one before, their first `len` by runs of `k`.
#[derive(Clone, Copy)]
pub(super) struct Runs<'a> {
    pub(super) sums: &'a [f32],
    pub(super) row: usize,
    pub(super) len: usize,
    pub(super) k: usize,
    pub(super) channels: usize,
}

/// Where one span's sums go: an image's output `ys` (`channels` rows,
/// its part's) at `span`.
pub(super) struct Out<'a> {
    pub(super) ys: &'a mut [f32],
    pub(super) channels: usize,
    pub(super) span: Span,
}

/// What one tile reads and writes.
pub(super) struct Tile<'a> {
    /// The block's `[input channel][tap][BLOCK]` weights for the planes.
    pub(super) weights: &'a [f32],
    /// The block's bias to start from, or none to add to the sums there
    /// (the planes are not the first input channels).
    pub(super) bias: Option<&'a [f32]>,
    pub(super) planes: &'a [f32],
    pub(super) geometry: &'a Geometry,
    pub(super) start: usize,
    /// [`Geometry::columns`] of the tile's positions.
    pub(super) columns: [u64; 3],
    /// [`Geometry::rows`] of the tile's positions where its columns have
    /// masks, else all set.
    pub(super) rows: [u64; 3],
    /// [`Geometry::taps_of`] the tile's positions: the taps to sum.
    pub(super) taps: Range<usize>,
    pub(super) sums: *mut f32,
}

/// The maximum of `activation` over `sums` as tract's pool takes it: from
/// f32::MIN, a value replaces the maximum only when greater (so a NaN
/// never does). Kept in 16 running maxima (lane i those of the values at
/// i modulo 16), then over the lanes: the same maximum, but for which of
/// two zeros of opposite signs it is.
#[inline(always)]
pub(super) fn max_of(sums: &[f32], activation: impl Fn(f32) -> f32) -> f32 {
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

/// The fastest tile of `isa`. [`substitute_decluttered`](super::substitute_decluttered)
/// puts [`DirectConv`] in tract's place at `avx2` and `avx512` only.
pub(super) fn tile_kernel(isa: Isa) -> TileKernel {
    #[cfg(target_arch = "x86_64")]
    {
        if isa.avx512() {
            return AVX512;
        }
        if isa.avx2() {
            return AVX2;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = isa;
    PORTABLE
}

/// Every tile of `isa`, fastest first, the portable one last.
#[cfg(test)]
pub(super) fn tile_kernels(isa: Isa) -> Vec<TileKernel> {
    let mut kernels = vec![];
    #[cfg(target_arch = "x86_64")]
    {
        if isa.avx512() {
            kernels.push(AVX512);
        }
        if isa.avx2() {
            kernels.push(AVX2);
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = isa;
    kernels.push(PORTABLE);
    kernels
}

#[cfg(target_arch = "x86_64")]
const AVX512: TileKernel = TileKernel {
    tile: 3 * 16,
    lanes: 16,
    run: |tile| {
        // SAFETY: an `Isa` at avx512 exists only where the CPU has
        // AVX-512F, AVX2 and FMA (`Isa::new`), and only such an `Isa`
        // selects this tile (`tile_kernel`).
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
};

#[cfg(target_arch = "x86_64")]
const AVX2: TileKernel = TileKernel {
    tile: 2 * 8,
    lanes: 8,
    run: |tile| {
        // SAFETY: an `Isa` at avx2 or avx512 exists only where the CPU has
        // AVX2 and FMA (`Isa::new`), and only such an `Isa` selects this
        // tile (`tile_kernel`).
        unsafe { x86::tile_avx2(tile) }
    },
    convolve: |conv, part, kernel| {
        // SAFETY: as above.
        unsafe { x86::convolve_avx2(conv, part, kernel) }
    },
    max_runs: |_, _, _, _| false,
};

/// Positions per portable tile.
pub(super) const PORTABLE_TILE: usize = 8;

pub(super) const PORTABLE: TileKernel = TileKernel {
    tile: PORTABLE_TILE,
    lanes: PORTABLE_TILE,
    run: portable_tile,
    convolve: DirectConv::run_part,
    max_runs: |_, _, _, _| false,
};

/// The reference tile, in plain Rust: a lane its tap's row or column
/// mask clears reads zero.
pub(super) fn portable_tile(tile: &Tile) {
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
