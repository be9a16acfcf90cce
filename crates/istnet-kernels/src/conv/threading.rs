//! A convolution's work split for two threads ([`Part`], [`split`]):
//! by images where there are several, else by blocks of output
//! channels, inside [`on_two_threads`](crate::on_two_threads).

use super::*;

/// A share of a [`DirectConv`]'s work, for one thread: the `images` of
/// each input piece's values `xs` (`all_images` in all) into `ys` (the
/// output of those images, or of one image the channels of `blocks`),
/// the added input's `added` values for the same outputs, `next` the
/// share of the next convolution's weights to prefetch.
pub(super) struct Part<'a> {
    pub(super) xs: &'a [&'a [f32]],
    pub(super) all_images: usize,
    pub(super) images: Range<usize>,
    pub(super) ys: &'a mut [f32],
    pub(super) added: Option<(Added, &'a [f32])>,
    /// The blocks of output channels, of `BLOCK` each.
    pub(super) blocks: Range<usize>,
    pub(super) height: usize,
    pub(super) width: usize,
    pub(super) next: &'a [f32],
}

/// A [`Part`] in two halves, one per thread, or whole; or, for an odd
/// batch, its images but the last, then the last, each to be halved in
/// turn (five images as two and two, then the fifth's blocks halved,
/// where three and two would leave one thread idle a fifth of the time).
pub(super) enum Halves<'a> {
    Two(Part<'a>, Part<'a>),
    One(Part<'a>),
    InTurn(Part<'a>, Part<'a>),
}

/// `part` in two at value `ys_at` of its output and `added_at(how,
/// values)` of its added input's values: the first with the first of
/// `images` and `blocks`, the second with the second, each half of the
/// next weights to prefetch.
pub(super) fn split<'a>(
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
