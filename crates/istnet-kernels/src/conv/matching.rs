//! Graph matching: which nodes of a decluttered graph a [`DirectConv`]
//! replaces ([`replacing`]: a convolution, or a 1x1 product with the
//! products summed with it, its bias, an added input, its activation and
//! a max after it), and the links for prefetching the next one's
//! weights ([`prefetch_next`]).

use super::*;

/// A 1x1 convolution as tract's declutter leaves it: the product of an
/// input with constant f32 weights.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Product {
    /// `[O, I]`.
    pub(super) weights: Vec<f32>,
    pub(super) channels_out: usize,
    pub(super) channels_in: usize,
    /// The output's axis of the output channels.
    pub(super) out_channels: usize,
    pub(super) layout: Layout,
}

impl Product {
    /// tract's `product` at `node` of a decluttered `model`, if it is f32
    /// weights `[O, I]` times an input whose first axis longer than 1 but
    /// the images' (a batch's, [`Layout::Channels`]) is I, or whose last
    /// such axis is, into an output whose first or last such axis is O,
    /// the input's other axes following in their order.
    pub(super) fn of(model: &TypedModel, node: &TypedNode, product: &EinSum) -> Option<Product> {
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
pub(crate) fn replacing(
    model: &TypedModel,
    node: &TypedNode,
    isa: Isa,
) -> Option<Replacement<DirectConv>> {
    let input = *node.inputs.first()?;
    let mut found = if let Some(conv) = node.op_as::<Conv>() {
        Replacement {
            op: DirectConv::replacing_conv(model, node, conv, isa)?,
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
            isa,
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
pub(super) fn summed_with(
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
pub(super) fn max_after(
    model: &TypedModel,
    node: &TypedNode,
    op: &DirectConv,
) -> Option<(usize, usize)> {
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
pub(crate) fn activation_after(
    model: &TypedModel,
    node: &TypedNode,
) -> Option<(Activation, usize)> {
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
pub(super) fn add_each(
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
pub(super) fn added_after(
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
pub(super) fn bias_after(
    model: &TypedModel,
    node: &TypedNode,
    channels: usize,
) -> Option<(Vec<f32>, usize)> {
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

/// A cursor over the cache lines of `values` to prefetch into L2, as
/// many per [`step`](Prefetch::step) as spread them over `steps`.
pub(super) struct Prefetch<'a> {
    pub(super) values: &'a [f32],
    pub(super) at: usize,
    pub(super) per_step: usize,
}

impl<'a> Prefetch<'a> {
    /// Values per cache line.
    const LINE: usize = 16;

    pub(super) fn new(values: &'a [f32], steps: usize) -> Prefetch<'a> {
        let lines = values.len().div_ceil(Self::LINE);
        Prefetch {
            values,
            at: 0,
            per_step: lines.div_ceil(steps.max(1)) * Self::LINE,
        }
    }

    /// Prefetches the next share of lines (on x86; elsewhere nothing).
    #[inline(always)]
    pub(super) fn step(&mut self) {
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
pub(crate) fn prefetch_next(model: &mut TypedModel) -> TractResult<()> {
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
