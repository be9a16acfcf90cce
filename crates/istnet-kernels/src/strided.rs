//! The reads of one column of a strided window along a row, shared by the
//! convolution by windows ([`Patches`](super::Patches)) and the max pool
//! ([`WindowMax`](super::WindowMax)): which outputs read inside the row,
//! and a pass over every stride-th value with the stride a constant where
//! it is 1 or 2, so that the compiler makes the loads vector loads and
//! shuffles.

use std::ops::Range;

/// The outputs j below `outputs` whose window offset `k` lies inside a
/// row of `size` values padded by `before`: 0 <= j·stride + k - before <
/// size.
pub(super) fn inside(
    stride: usize,
    before: usize,
    size: usize,
    k: usize,
    outputs: usize,
) -> Range<usize> {
    let first = before.saturating_sub(k).div_ceil(stride).min(outputs);
    let end = (size + before)
        .checked_sub(k)
        .map_or(0, |inside| inside.div_ceil(stride))
        .min(outputs);
    first..end.max(first)
}

/// `update(out, value)` for each of `out` and every `stride`-th value of
/// `line` from its first.
#[inline(always)]
pub(super) fn each<T: Copy>(out: &mut [T], line: &[T], stride: usize, update: impl Fn(&mut T, T)) {
    match stride {
        1 => each_of::<T, 1>(out, line, update),
        2 => each_of::<T, 2>(out, line, update),
        _ => {
            for (out, &value) in out.iter_mut().zip(line.iter().step_by(stride)) {
                update(out, value);
            }
        }
    }
}

/// [`each`] with the stride a constant.
#[inline(always)]
fn each_of<T: Copy, const STRIDE: usize>(out: &mut [T], line: &[T], update: impl Fn(&mut T, T)) {
    let (chunks, rest) = line.as_chunks::<STRIDE>();
    let whole = chunks.len().min(out.len());
    let (inside, last) = out.split_at_mut(whole);
    for (out, values) in inside.iter_mut().zip(chunks) {
        update(out, values[0]);
    }
    // The last read where the line ends within its chunk.
    if let (Some(out), Some(&value)) = (last.first_mut(), rest.first()) {
        update(out, value);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// By hand: stride 2, padding 3, a row of 10; window offset 0 reads
    /// from output 2 (column 1) to 6 (column 9), offset 6 from output 0
    /// (column 3) to 3 (column 9).
    #[test]
    fn reads_inside_the_row() {
        assert_eq!(inside(2, 3, 10, 0, 8), 2..7);
        assert_eq!(inside(2, 3, 10, 6, 8), 0..4);
        assert_eq!(inside(2, 3, 10, 0, 4), 2..4);
        assert_eq!(inside(1, 0, 3, 5, 8), 0..0);
        let line: Vec<f32> = (0..9).map(|v| v as f32).collect();
        for (stride, want) in [
            (1, vec![0.0, 1.0, 2.0]),
            (2, vec![0.0, 2.0, 4.0]),
            (3, vec![0.0, 3.0, 6.0]),
        ] {
            let mut out = [0.0; 3];
            each(&mut out, &line, stride, |out, value| *out = value);
            assert_eq!(out.to_vec(), want, "stride {stride}");
        }
        let mut out = [0.0; 5];
        each(&mut out, &line, 2, |out, value| *out += value);
        assert_eq!(out, [0.0, 2.0, 4.0, 6.0, 8.0]);
    }
}
