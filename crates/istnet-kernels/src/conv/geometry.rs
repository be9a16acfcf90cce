//! Where a convolution's tiles read and write: the planes' rows and
//! padding, the taps' offsets and masks, the spans and bands of
//! positions ([`Geometry`]), and the strided convolutions' windows
//! ([`Patches`]).

use super::*;

/// The windows of a convolution of any kernel, stride and padding (the
/// ResNet stem's 7x7, stride 2, padding 3) on images of one size, as the
/// input channels (input channel, ky, kx: the OIHW weights' order) of a
/// 1x1 convolution over the output positions: each span's are written
/// into the planes (zero where a window reaches into the padding), and
/// the 1x1 tiles sum them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Patches {
    pub(super) batched: bool,
    pub(super) channels: usize,
    pub(super) kernel: [usize; 2],
    pub(super) stride: [usize; 2],
    /// Rows above and columns left of the image in the windows of output
    /// (0, 0).
    pub(super) before: [usize; 2],
    /// Input height and width.
    pub(super) input: [usize; 2],
    /// Output height and width.
    pub(super) output: [usize; 2],
}

impl Patches {
    /// Channels, height and width of the images.
    pub(super) fn image(&self) -> [usize; 3] {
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
    pub(super) fn fill(
        &self,
        planes: &mut [f32],
        plane: usize,
        pixels: &[f32],
        start: usize,
        len: usize,
    ) {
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
pub(super) struct Span {
    pub(super) start: usize,
    pub(super) positions: usize,
}

/// Where a tile reads and writes, for images of one size.
#[derive(Clone, Copy)]
pub(super) struct Geometry {
    pub(super) width: usize,
    /// Row length in the planes and in the sums: the width, or the width
    /// and `dilation` zeros of padding (see [`Geometry::new`]).
    pub(super) row: usize,
    pub(super) dilation: usize,
    /// Positions computed per output channel: height · row, rounded up
    /// to whole tiles.
    pub(super) positions: usize,
    /// Length of one input channel's plane.
    pub(super) plane: usize,
    /// Offset of each tap from the position it sums into (the first
    /// `taps`), by rows of taps ([`row_of`], [`column_of`]).
    pub(super) offsets: [usize; MAX_TAPS],
    pub(super) taps: usize,
    pub(super) height: usize,
    /// The image's position of this geometry's first: 0 but in a band
    /// ([`Geometry::band`]); `positions` and `plane` are the band's, the
    /// rest the image's.
    pub(super) from: usize,
    /// The image's dilation d where its positions are its phases
    /// ([`Geometry::phases`]): each position of the geometry, `width` by
    /// `height` and dilation 1, is `d·d` values of the planes and sums,
    /// one per phase. 1 for the image's own positions.
    pub(super) phases: usize,
}

/// Most positions per tile: a tile's masks are bits of a `u64`.
pub(super) const MAX_TILE: usize = 64;

impl Geometry {
    /// The rows are padded (the d zeros after a row its right padding and
    /// the next row's left, no masks) unless that computes more than 1/8
    /// more positions than rows of the width alone with masked taps: the
    /// masked loads cost about that much more (the 3x3 bench at 96 x 96),
    /// the padding a quarter of the positions at 12 x 12 and 1 % at 96 x
    /// 96.
    pub(super) fn new(
        height: usize,
        width: usize,
        side: usize,
        dilation: usize,
        tile: usize,
    ) -> Geometry {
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
    pub(super) fn phases(height: usize, width: usize, tile: usize) -> Geometry {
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
    pub(super) fn band(&self, from: usize, len: usize) -> Geometry {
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
    pub(super) fn columns(&self, start: usize, tile: usize) -> [u64; 3] {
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
    pub(super) fn rows(&self, start: usize, tile: usize) -> [u64; 3] {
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
    pub(super) fn taps_of(&self, start: usize, tile: usize) -> Range<usize> {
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
    pub(super) fn fill_transposed(
        &self,
        planes: &mut [f32],
        pixels: &[f32],
        channels: usize,
        isa: Isa,
    ) {
        transpose(
            pixels,
            channels,
            planes,
            self.plane,
            (pixels.len() / channels, channels),
            isa,
        );
    }

    pub(super) fn offsets(&self) -> &[usize] {
        &self.offsets[..self.taps]
    }

    /// Writes one channel's `plane`, from the image's `pixels` (its rows
    /// of `width`): the image's plane is those rows after `dilation` rows
    /// of zeros and `dilation` zeros more, each row followed by its
    /// padding (if any), zeros past the last; a band's, that plane's
    /// values from the band's first position.
    pub(super) fn fill(&self, plane: &mut [f32], pixels: &[f32]) {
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
    pub(super) fn fill_phases(&self, plane: &mut [f32], pixels: &[f32]) {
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
