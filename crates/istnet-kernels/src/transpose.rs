//! Transposes of f32 blocks between a 1x1 convolution's planes and
//! tensors whose channels are the contiguous axis ([`transpose`]): by
//! 8 x 8 blocks in AVX registers on x86 at `avx2` and `avx512` (24
//! shuffles for 64 values, where a value at a time is a load and a store
//! each), a value at a time for what is left and elsewhere.

use crate::Isa;

/// `dst[c · dst_stride + r] = src[r · src_stride + c]` for every row `r`
/// below `rows` and column `c` below `columns`; the rest of `dst` as it
/// was; in the instructions of `isa`.
///
/// # Panics
/// If `src` or `dst` is too short for the block.
#[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
pub(super) fn transpose(
    src: &[f32],
    src_stride: usize,
    dst: &mut [f32],
    dst_stride: usize,
    (rows, columns): (usize, usize),
    isa: Isa,
) {
    if rows == 0 || columns == 0 {
        return;
    }
    assert!(
        src.len() >= (rows - 1) * src_stride + columns
            && dst.len() >= (columns - 1) * dst_stride + rows,
        "transpose: {rows} x {columns} block past a buffer"
    );
    // Set by the AVX blocks only, where the target has them.
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))]
    let (mut rows_done, mut columns_done) = (0, 0);
    #[cfg(target_arch = "x86_64")]
    if isa.avx2() {
        (rows_done, columns_done) = (rows / 8 * 8, columns / 8 * 8);
        for r in (0..rows_done).step_by(8) {
            for c in (0..columns_done).step_by(8) {
                // SAFETY: an `Isa` at avx2 or avx512 exists only where the
                // CPU has AVX2, so AVX (`Isa::new`); the 8 x 8 block from
                // (r, c) lies inside both buffers (asserted above).
                unsafe {
                    x86::block(
                        src.as_ptr().add(r * src_stride + c),
                        src_stride,
                        dst.as_mut_ptr().add(c * dst_stride + r),
                        dst_stride,
                    )
                }
            }
        }
    }
    // The columns right of the blocks for their rows, then every column of
    // the rows below them.
    for r in 0..rows {
        let from = if r < rows_done { columns_done } else { 0 };
        for c in from..columns {
            dst[c * dst_stride + r] = src[r * src_stride + c];
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    //! The 8 x 8 block in AVX: pairs of rows interleaved, then pairs of
    //! pairs, then the 128-bit halves exchanged.

    use std::arch::x86_64::*;

    /// Transposes the 8 x 8 block at `src` (rows `src_stride` apart) to
    /// `dst` (rows `dst_stride` apart).
    ///
    /// # Safety
    /// The CPU has AVX; both blocks lie inside their buffers.
    #[target_feature(enable = "avx")]
    pub(super) unsafe fn block(
        src: *const f32,
        src_stride: usize,
        dst: *mut f32,
        dst_stride: usize,
    ) {
        // SAFETY: the rows read and written lie inside the blocks.
        unsafe {
            let r: [__m256; 8] = std::array::from_fn(|i| _mm256_loadu_ps(src.add(i * src_stride)));
            let t: [__m256; 8] = std::array::from_fn(|i| {
                let (a, b) = (r[i / 2 * 2], r[i / 2 * 2 + 1]);
                if i % 2 == 0 {
                    _mm256_unpacklo_ps(a, b)
                } else {
                    _mm256_unpackhi_ps(a, b)
                }
            });
            // u[4h + j]: the rows 4h..4h + 4 of columns {j, j + 4} of
            // each 128-bit half.
            let u: [__m256; 8] = std::array::from_fn(|i| {
                let (h, j) = (i / 4, i % 4);
                let (a, b) = (t[4 * h + j / 2], t[4 * h + j / 2 + 2]);
                if j % 2 == 0 {
                    _mm256_shuffle_ps::<0x44>(a, b)
                } else {
                    _mm256_shuffle_ps::<0xEE>(a, b)
                }
            });
            for j in 0..4 {
                _mm256_storeu_ps(
                    dst.add(j * dst_stride),
                    _mm256_permute2f128_ps::<0x20>(u[j], u[4 + j]),
                );
                _mm256_storeu_ps(
                    dst.add((j + 4) * dst_stride),
                    _mm256_permute2f128_ps::<0x31>(u[j], u[4 + j]),
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::transpose;
    use crate::Isa;

    #[test]
    fn transposes_blocks_and_edges() {
        let levels = Isa::supported();
        let cases = [(8, 8), (16, 24), (9, 17), (3, 5), (1, 1), (0, 4), (24, 7)];
        for (isa, (rows, columns)) in levels.iter().flat_map(|&i| cases.map(|c| (i, c))) {
            let (src_stride, dst_stride) = (columns + 3, rows + 5);
            let src: Vec<f32> = (0..rows * src_stride).map(|i| i as f32).collect();
            let mut dst = vec![-1.0; columns * dst_stride];
            transpose(&src, src_stride, &mut dst, dst_stride, (rows, columns), isa);
            for c in 0..columns {
                for r in 0..dst_stride {
                    let want = if r < rows {
                        (r * src_stride + c) as f32
                    } else {
                        -1.0
                    };
                    assert_eq!(
                        dst[c * dst_stride + r],
                        want,
                        "{isa}: {rows} x {columns}: ({r}, {c})"
                    );
                }
            }
        }
    }
}
