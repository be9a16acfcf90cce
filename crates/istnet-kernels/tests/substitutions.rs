//! What the kernels replace in the exported graphs, counted per kind and
//! per instruction-set level: a tract upgrade (or an export change) that
//! stops a pattern from matching fails here by name, instead of running
//! silently slower.
//!
//! Where a kernel replaces one ONNX operator, the count wanted is read
//! from the ONNX file itself (`GatherElements`, `ReduceMean`, the 3x3
//! `MaxPool`, the (1, K) `MaxPool`s of PointNet++, `QuantizeLinear`,
//! `QLinearConv`). Where it replaces a pattern tract's declutter makes
//! (the convolutions' products, the resizings' products, PointNet++'s
//! gathers), the count is the graphs' structure, the same for the edge and
//! paper configurations (docs/MODEL.md, "Kernels").
//!
//! The shipped edge graph (models/istnet-edge.onnx) is checked always;
//! the exported edge and paper graphs and their int8 forms where
//! `ISTNET_MODELS` holds them (as for tests/tract_models.rs).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use istnet_kernels::{optimise_with_kernels, Isa};
use tract_onnx::pb::NodeProto;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::matmul::optimized::OptMatMul;

#[path = "support/vectors.rs"]
#[allow(dead_code)]
mod vectors;

/// The kernels' operators, by name.
const KINDS: [&str; 14] = [
    "DirectConv",
    "SparseProduct",
    "WeightedGather",
    "RowGather",
    "ElementGather",
    "SubRepeated",
    "MeanOverAxis",
    "MaxOverLastAxis",
    "WindowMax",
    "QuantizeU8",
    "RequantizedSum",
    "PatchesK4",
    "PackK4",
    "ProductK4",
];

/// Nodes per kind of the kernels in `onnx`'s plan at `isa`.
fn found(onnx: &Path, isa: Isa) -> TractResult<BTreeMap<&'static str, usize>> {
    let v = vectors::Vectors::read(&onnx.with_extension("vectors"))?;
    let facts = vectors::facts(v.inputs.iter().map(|n| &n.tensor));
    let (model, _) = optimise_with_kernels(onnx, &facts, isa)?;
    let mut counts = BTreeMap::new();
    for node in model.nodes() {
        if let Some(kind) = KINDS.iter().find(|k| **k == node.op().name()) {
            *counts.entry(*kind).or_insert(0) += 1;
        }
    }
    Ok(counts)
}

/// The widths of the panels tract packs for `onnx`'s int8 products, one
/// per product, at the most portable level (where tract runs every
/// product): its kernels' choice, which follows the CPU or
/// `TRACT_CPU_ISA`, whatever the level.
fn tract_panel_widths(onnx: &Path) -> TractResult<Vec<usize>> {
    let v = vectors::Vectors::read(&onnx.with_extension("vectors"))?;
    let facts = vectors::facts(v.inputs.iter().map(|n| &n.tensor));
    let (portable, _) = optimise_with_kernels(onnx, &facts, Isa::supported()[0])?;
    Ok(portable
        .nodes()
        .iter()
        .filter_map(|node| node.op_as::<OptMatMul>())
        .filter(|op| op.c_fact.datum_type == DatumType::U8)
        .filter_map(k4_width)
        .collect())
}

/// The names of the outputs of the ONNX graph's `op_type` nodes.
fn onnx_outputs(onnx: &Path, op_type: &str) -> TractResult<Vec<String>> {
    let proto = tract_onnx::onnx().proto_model_for_path(onnx)?;
    let graph = proto.graph.context("no graph")?;
    let nodes = graph.node.iter().filter(|n| n.op_type == op_type);
    Ok(nodes.flat_map(|n| n.output.iter().cloned()).collect())
}

/// The ONNX file's nodes that `wanted` picks.
fn onnx_nodes(onnx: &Path, wanted: impl Fn(&NodeProto) -> bool) -> TractResult<usize> {
    let proto = tract_onnx::onnx().proto_model_for_path(onnx)?;
    let graph = proto.graph.context("no graph")?;
    Ok(graph.node.iter().filter(|n| wanted(n)).count())
}

/// The ONNX file's quantizations of a sum of a dequantization and another
/// value, through a ReLU or not, each of the three read only by the next.
fn requantized_sums(onnx: &Path) -> TractResult<usize> {
    quantizations_of(onnx, false, |graph, node| {
        node.op_type == "Add"
            && node.input.iter().any(|i| {
                graph
                    .producer(i)
                    .is_some_and(|n| n.op_type == "DequantizeLinear" && graph.alone(n))
            })
    })
}

/// The ONNX file's quantizations of the ReLU of a difference (PointNet++'s
/// grouped features minus their centroid's), each read only by the next.
fn quantized_differences(onnx: &Path) -> TractResult<usize> {
    quantizations_of(onnx, true, |_, node| node.op_type == "Sub")
}

/// The ONNX graph's nodes, looked up by their outputs.
struct Graph(Vec<NodeProto>);

impl Graph {
    fn producer(&self, output: &str) -> Option<&NodeProto> {
        self.0.iter().find(|n| n.output.iter().any(|o| o == output))
    }

    /// The node before `node`'s first input, or, where that is a
    /// transpose read once (it leaves with tract's declutter), the node
    /// before it.
    fn before_transpose(&self, node: &NodeProto) -> Option<&NodeProto> {
        let before = self.producer(node.input.first()?)?;
        match before.op_type.as_str() {
            "Transpose" if self.alone(before) => self.producer(before.input.first()?),
            _ => Some(before),
        }
    }

    /// Whether `node`'s first output is read once.
    fn alone(&self, node: &NodeProto) -> bool {
        let output = node.output.first();
        let readers = self.0.iter().flat_map(|n| &n.input);
        readers.filter(|i| Some(*i) == output).count() == 1
    }
}

/// The ONNX file's `QuantizeLinear`s of a node `source` picks, through a
/// ReLU (or, unless `relu`, not) and a transpose or not, each read only by
/// the next.
fn quantizations_of(
    onnx: &Path,
    relu: bool,
    source: impl Fn(&Graph, &NodeProto) -> bool,
) -> TractResult<usize> {
    let proto = tract_onnx::onnx().proto_model_for_path(onnx)?;
    let graph = Graph(proto.graph.context("no graph")?.node);
    let picked = |node: &NodeProto| graph.alone(node) && source(&graph, node);
    let quantizations = graph.0.iter().filter(|n| n.op_type == "QuantizeLinear");
    Ok(quantizations
        .filter_map(|q| graph.before_transpose(q))
        .filter(|x| match x.op_type.as_str() {
            "Relu" => {
                graph.alone(x)
                    && x.input
                        .first()
                        .and_then(|i| graph.producer(i))
                        .is_some_and(picked)
            }
            _ => !relu && picked(x),
        })
        .count())
}

/// Whether `node` is a `MaxPool` whose kernel is `(1, K)`.
fn max_over_neighbours(node: &NodeProto) -> bool {
    node.op_type == "MaxPool"
        && node
            .attribute
            .iter()
            .any(|a| a.name == "kernel_shape" && a.ints.first() == Some(&1))
}

/// Nodes per kind the kernels should replace in `onnx` at `isa`.
fn wanted(onnx: &Path, isa: Isa) -> TractResult<BTreeMap<&'static str, usize>> {
    let op = |name: &str| onnx_nodes(onnx, |n| n.op_type == name);
    let int8_convolutions = op("QLinearConv")?;
    let float_kernels = isa.avx2();
    let mut wanted = BTreeMap::from([
        ("ElementGather", op("GatherElements")?),
        ("MeanOverAxis", op("ReduceMean")?),
        (
            "WindowMax",
            onnx_nodes(onnx, |n| n.op_type == "MaxPool" && !max_over_neighbours(n))?,
        ),
        (
            "QuantizeU8",
            op("QuantizeLinear")? - requantized_sums(onnx)? - quantized_differences(onnx)?,
        ),
        ("RequantizedSum", requantized_sums(onnx)?),
        // PointNet++: four levels of grouping, each a gather of the
        // neighbours' rows and of the centroids' (8), the three-NN
        // interpolation of four feature propagations (4 weighted, 4
        // plain rows of the category's features), and the grouped
        // features minus their centroid's after every first layer but
        // the first level's single scale.
        ("RowGather", 12),
        ("WeightedGather", 4),
        ("SubRepeated", 9),
    ]);
    if float_kernels {
        // On x86 with AVX2 the float convolution takes the (1, K) max
        // pools in, after the products it computes.
        wanted.insert("DirectConv", 84 - int8_convolutions);
        // The PSP priors' and the upsamplings' bilinear resizings, two
        // products each, at each of the graph's 14 resizings.
        wanted.insert("SparseProduct", 28);
    } else {
        wanted.insert("MaxOverLastAxis", onnx_nodes(onnx, max_over_neighbours)?);
    }
    if isa.neon() {
        // On aarch64 the resizings whose matrices skip terms (tract's
        // NEON products keep the others): the PSP priors from 3 and from
        // 6 and the three x2 upsamplings, two products each.
        wanted.insert("SparseProduct", 10);
    }
    // The int8 products' packed operands (the activations of each
    // quantized 1x1 convolution), where tract's int8 kernels read panels
    // of four rows: those of the dot-product and VNNI instructions
    // (tract's, which follow the CPU or `TRACT_CPU_ISA`, not the level).
    if int8_convolutions > 0 && (tract_reads_k4_panels() || isa.widened_int8()) {
        wanted.insert("PackK4", int8_convolutions);
    }
    if int8_convolutions > 0 && tiles_read_tracts_panels(isa) {
        // Those whose panels the level's tiles read: all where they read
        // every width tract packs.
        let widths = tract_panel_widths(onnx)?;
        let products = match tiles_read_every(&widths, isa) {
            true => int8_convolutions,
            false => widths
                .iter()
                .filter(|r| tile_widths(isa).contains(r))
                .count(),
        };
        wanted.insert("ProductK4", products);
    }
    Ok(wanted)
}

/// The widths of the panels the crate's int8 tiles read at `isa`
/// (docs/MODEL.md, "Kernels"): 8 columns with SDOT, with AVX-VNNI's ymm
/// registers and with AVX2's 16-bit products, 8 and 16 with AVX-512
/// VNNI; none elsewhere.
fn tile_widths(isa: Isa) -> &'static [usize] {
    use istnet_kernels::Level;
    match isa.level() {
        Level::Dotprod | Level::AvxVnni | Level::Avx2 | Level::Avx512 => &[8],
        Level::Avx512Vnni => &[8, 16],
        _ => &[],
    }
}

/// Whether the level's tiles read the panels of tract's int8 kernels on
/// this CPU: `PackedI8K4` ones (its dot-product and VNNI kernels), or at
/// the widened levels its plain ones, which the crate writes as
/// `PackedI8K4` instead.
fn tiles_read_tracts_panels(isa: Isa) -> bool {
    !tile_widths(isa).is_empty() && (tract_reads_k4_panels() || isa.widened_int8())
}

/// Whether the level's tiles read panels of each of tract's `widths`.
fn tiles_read_every(widths: &[usize], isa: Isa) -> bool {
    widths.iter().all(|r| tile_widths(isa).contains(r))
}

/// The width of the `PackedI8K4` panels tract's kernel reads in `op`,
/// where it reads such panels of both operands.
fn k4_width(op: &OptMatMul) -> Option<usize> {
    use tract_linalg::mmm::MMMInputFormat;
    use tract_linalg::pack::PackedI8K4;
    let r = |f: &dyn MMMInputFormat| f.downcast_ref::<PackedI8K4>().map(|f| f.r);
    let (a, b) = op.mmm.first()?.packings().get(1)?;
    let width = r(&**a)?;
    (r(&**b)? == width).then_some(width)
}

/// Whether tract's int8 kernels on this CPU read `PackedI8K4` panels.
fn tract_reads_k4_panels() -> bool {
    use tract_linalg::isa::{native, Isa as Tract};
    let k4 = [
        Tract::Aarch64DotProd,
        Tract::X86_64Avx512Vnni,
        Tract::X86_64AvxVnni,
    ];
    k4.into_iter().any(|isa| native().has(isa))
}

/// Every level's counts against the wanted ones, all mismatches in one
/// message.
fn check(onnx: &Path) -> Vec<String> {
    let mut wrong = vec![];
    for isa in Isa::supported() {
        let (found, wanted) = match (found(onnx, isa), wanted(onnx, isa)) {
            (Ok(f), Ok(w)) => (f, w),
            (Err(e), _) | (_, Err(e)) => {
                wrong.push(format!("{} at {isa}: {e:?}", onnx.display()));
                continue;
            }
        };
        for kind in KINDS {
            let (f, w) = (found.get(kind).copied(), wanted.get(kind).copied());
            if f.unwrap_or(0) != w.unwrap_or(0) {
                wrong.push(format!(
                    "{} at {isa}: {kind} replaced {} times, wanted {}",
                    onnx.display(),
                    f.unwrap_or(0),
                    w.unwrap_or(0)
                ));
            }
        }
        println!("{} at {isa}: {found:?}", onnx.display());
    }
    wrong
}

#[test]
fn shipped_edge_graph() {
    let wrong = check(&vectors::in_workspace("models/istnet-edge.onnx"));
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

#[test]
#[ignore = "needs models exported by training/ (see tests/tract_models.rs)"]
fn exported_graphs() {
    let dir =
        vectors::in_workspace(&std::env::var("ISTNET_MODELS").unwrap_or("target/models".into()));
    let mut wrong = vec![];
    let mut checked = 0;
    for name in [
        "istnet-edge",
        "istnet-edge-fast",
        "istnet-paper",
        "istnet-paper-fast",
    ] {
        let onnx = dir.join(name).with_extension("onnx");
        if onnx.exists() {
            wrong.extend(check(&onnx));
            checked += 1;
        }
    }
    assert!(checked > 0, "no exported graphs in {}", dir.display());
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

/// The shipped int8 graph (every convolution int8): at every level each of
/// its int8 products is either the crate's `ProductK4` or tract's own, at
/// `dotprod`, `avxvnni` and `avx512vnni`, and at `avx2` and `avx512` (which
/// read tract's plain panels too, packed again), none whose panels (packed
/// by tract's kernels, which follow the CPU or `TRACT_CPU_ISA`) the level's
/// tiles read is tract's, and where they read all of tract's panels at most
/// the matrix-vector ones (one output column, which tract's matrix-vector
/// kernels may take) are, and elsewhere all are, and there some of
/// PointNet++'s maxima over the neighbours are left out of the plan (pooled
/// into the product before them); every float-to-uint8 border is
/// `QuantizeU8` or, after the sum of a dequantization and another value,
/// `RequantizedSum`, or, after PointNet++'s differences, their
/// `SubRepeated`, every other uint8-to-float one `DequantizeU8`, the PReLUs
/// after the dequantizations (their clips) taken into it; no `PackK4` of a
/// `ProductK4`'s output read by nothing else (the product writes the
/// panels); tract's offsets of uint8 values into int8 run only where the
/// node before them is not the crate's `ProductK4` or `QuantizeU8`, or
/// feeds others too.
#[test]
fn shipped_int8_graph_runs_its_products_on_integer_kernels() {
    use istnet_kernels::{Activation, DequantizeU8, SubRepeated};
    use tract_onnx::tract_core::internal::DimLike;
    use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
    use tract_onnx::tract_core::ops::matmul::pack::DynPackedExoticFact;
    let onnx = vectors::in_workspace("models/istnet-edge-int8.onnx");
    let products = onnx_nodes(&onnx, |n| n.op_type == "QLinearConv").expect("the int8 graph");
    let borders = onnx_nodes(&onnx, |n| n.op_type == "QuantizeLinear").expect("the int8 graph");
    let dequantized = onnx_outputs(&onnx, "DequantizeLinear").expect("the int8 graph");
    let prelus = onnx_nodes(&onnx, |n| {
        n.op_type == "Clip" && n.input.first().is_some_and(|i| dequantized.contains(i))
    })
    .expect("the int8 graph");
    assert!(products > 60, "{products} int8 convolutions");
    assert!(prelus > 0, "no PReLU after a dequantization");
    let requantized = requantized_sums(&onnx).expect("the int8 graph");
    let quantized = quantized_differences(&onnx).expect("the int8 graph");
    assert!(quantized > 0, "no quantization of a difference");
    assert!(
        requantized > 0,
        "no quantization of a sum after a dequantization"
    );
    let v = vectors::Vectors::read(&onnx.with_extension("vectors")).expect("vectors");
    let facts = vectors::facts(v.inputs.iter().map(|n| &n.tensor));
    let tract_widths = tract_panel_widths(&onnx).expect("the plan");
    for isa in Isa::supported() {
        let (model, _) = optimise_with_kernels(&onnx, &facts, isa).expect("the plan");
        let tiled = tile_widths(isa);
        let (mut ours, mut matvec_by_tract, mut matrices_by_tract, mut quantize) = (0, 0, 0, 0);
        let mut tiled_by_tract = 0;
        let (mut dequantize, mut dequantize_by_tract, mut sums) = (0, 0, 0);
        let (mut differences, mut convs, mut narrow, mut tables) = (0, 0, 0, 0);
        for node in model.nodes() {
            if node.op().name() == "PackK4" {
                let fact = &node.outputs[0].fact;
                let columns = fact
                    .exotic_fact()
                    .and_then(|f| f.downcast_ref::<DynPackedExoticFact>())
                    .and_then(|f| f.mn.to_usize().ok());
                let per_image: usize = fact
                    .shape
                    .iter()
                    .skip(1)
                    .filter_map(|d| d.to_usize().ok())
                    .product();
                narrow += usize::from(columns.is_some_and(|c| c < 16) && per_image > 1);
            }
            match node.op().name().as_ref() {
                "ProductK4" => ours += 1,
                "ConvK4" => {
                    ours += 1;
                    convs += 1;
                }
                "QuantizeU8" => quantize += 1,
                "TableConcat" => tables += 1,
                "RequantizedSum" => sums += 1,
                "SubRepeated" => {
                    let quantized = node
                        .op_as::<SubRepeated>()
                        .and_then(|op| op.quantize.as_ref());
                    differences += usize::from(quantized.is_some());
                }
                "DequantizeU8" => dequantize += 1,
                "DequantizeLinearF32" => dequantize_by_tract += 1,
                _ => {}
            }
            let Some(op) = node.op_as::<OptMatMul>() else {
                continue;
            };
            if op.c_fact.datum_type != DatumType::U8 {
                continue;
            }
            let columns = op
                .c_n_axis
                .and_then(|axis| op.c_fact.shape.get(axis)?.to_usize().ok())
                .unwrap_or(1);
            if columns == 1 {
                matvec_by_tract += 1;
            } else {
                matrices_by_tract += 1;
                tiled_by_tract += usize::from(k4_width(op).is_some_and(|r| tiled.contains(&r)));
            }
        }
        let plan = model.eval_order().expect("the plan's order");
        // Whether `node`'s input is one of `kinds` read by `node` alone in
        // the plan.
        let alone_after = |node: &TypedNode, kinds: &[&str]| {
            let input = model.node(node.inputs[0].node);
            let readers = input.outputs[0].successors.iter();
            let read = readers.filter(|s| plan.contains(&s.node)).count();
            kinds.contains(&input.op().name().as_ref()) && read == 1
        };
        let kept = |kind: &str, after: &[&str]| {
            plan.iter()
                .map(|&id| model.node(id))
                .filter(|node| node.op().name() == kind && alone_after(node, after))
                .count()
        };
        let offsets_kept = kept("OffsetU8asI8", &["ProductK4", "ConvK4", "QuantizeU8"]);
        let packs_kept = kept("PackK4", &["ProductK4"]);
        // Over the model's nodes, not the plan's: a concatenation through
        // tables reads past the dequantizations it made its tables of.
        let with_prelu = model
            .nodes()
            .iter()
            .filter_map(|node| node.op_as::<ElementWiseOp>())
            .filter_map(|op| op.0.downcast_ref::<DequantizeU8>())
            .filter(|op| matches!(op.activation, Activation::PRelu { .. }))
            .count();
        let maxima = |nodes: &mut dyn Iterator<Item = usize>| {
            nodes
                .filter(|&id| model.node(id).op().name() == "MaxOverLastAxis")
                .count()
        };
        let all_maxima = maxima(&mut (0..model.nodes().len()));
        let pooled = all_maxima - maxima(&mut plan.iter().copied());
        let at = format!(
            "at {isa}: {ours} ProductK4 or ConvK4 ({convs} ConvK4, {pooled} of {all_maxima} \
             maxima pooled), \
             tract {matrices_by_tract} products and {matvec_by_tract} matrix-vector ones"
        );
        assert_eq!(ours + matrices_by_tract + matvec_by_tract, products, "{at}");
        assert_eq!(sums, requantized, "{at}: RequantizedSum");
        assert_eq!(differences, quantized, "{at}: SubRepeated quantized");
        assert_eq!(
            quantize + tables + sums + differences,
            borders,
            "{at}: quantizations"
        );
        let lookups = isa.avx512_vbmi() || isa.neon();
        assert_eq!(
            tables > 0,
            lookups,
            "{at}: {tables} concatenations through tables"
        );
        assert!(dequantize > 0, "{at}: no DequantizeU8");
        assert_eq!(
            dequantize_by_tract, 0,
            "{at}: tract's DequantizeLinearF32 left"
        );
        assert_eq!(with_prelu, prelus, "{at}: PReLUs taken into DequantizeU8");
        assert_eq!(
            offsets_kept, 0,
            "{at}: offsets after ProductK4 or QuantizeU8"
        );
        assert_eq!(packs_kept, 0, "{at}: packs of a ProductK4's output alone");
        // An image's 1x1 convolutions are one product over its rows and
        // columns, not one product per row of under a panel's columns.
        assert_eq!(
            narrow, 0,
            "{at}: packs of under 16 columns, several an image"
        );
        if tiles_read_tracts_panels(isa) {
            assert_eq!(tiled_by_tract, 0, "{at}: of panels the level's tiles read");
            assert!(matvec_by_tract <= 3, "{at}");
            if tiles_read_every(&tract_widths, isa) {
                assert_eq!(matrices_by_tract, 0, "{at}");
                assert!(pooled > 0, "{at}");
            } else {
                // tract follows the CPU, not the level (TRACT_CPU_ISA
                // cuts it to the level's panels).
                println!("{at}: tract's panels {tract_widths:?} wide, the tiles {tiled:?}");
            }
            // The 3x3s that keep the image's size, patches and product
            // one, where tract packs 16-column panels.
            let wide = isa.avx512_vnni() && tract_widths.contains(&16);
            assert_eq!(convs > 0, wide, "{at}: ConvK4");
        } else {
            assert_eq!((ours, pooled), (0, 0), "{at}");
        }
        println!("{at}");
    }
}
