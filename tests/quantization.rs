//! The quantization accuracy tests: the shipped int8 model
//! (models/istnet-edge-int8.onnx) against the shipped float model on the
//! frames of tests/fixtures/sim_test_8, both run by tract through the
//! pipeline with the recorded masks.
//!
//! - Per object, how far int8 moves the float pose: rotation in degrees
//!   (for bottle, bowl and can, whose rotation about their axis is not
//!   defined, the angle between the axes), translation and size in
//!   millimetres. The median and the largest over the fixture's objects
//!   must stay within [`TOLERANCE`], stated from the full test split
//!   (models/MODEL_CARD.md, "int8").
//! - The evaluator's eight columns of both models on the fixture: int8 at
//!   most [`COLUMN_DROP`] points below float on each.
//! - The check fails on a model whose quantization is wrong: one
//!   convolution's weight scale doubled.
//!
//! Named `pipeline_*`: cross/build.sh skips these under emulation, where
//! the aarch64 int8 graph is checked against ONNX Runtime's outputs
//! (crates/istnet-kernels/tests/tract_models.rs).

#[path = "support/fixture.rs"]
mod fixture;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use istnet_edge::eval::{self, Prediction};
use istnet_edge::model::tract_onnx::pb::ModelProto;
use istnet_edge::model::tract_onnx::{self, prelude::Framework};
use prost::Message as _;

use fixture::{fixture_columns, fixture_results, in_crate, FIXTURE, FLOAT, INT8};

/// Bounds on how far int8 moves a pose, per measure: (median, largest)
/// over the fixture's objects, rotation in degrees, translation and size
/// in millimetres. From the full test split (1288 objects, the model
/// card's "int8" table): twice its median, and its largest rounded up.
const TOLERANCE: [(&str, f64, f64); 3] = [
    ("rotation (degrees)", 0.4, 12.0),
    ("translation (mm)", 0.6, 5.0),
    ("size (mm)", 1.0, 5.0),
];

/// Points an int8 column may fall below the float one on the fixture
/// (31 objects: one object moves a category's column by several points;
/// on the test split, the card's bar is 1 point).
const COLUMN_DROP: f64 = 5.0;

/// The predictions of a results file for the fixture, frame by frame
/// in file order, as the evaluator reads them.
fn predictions(results: &Path) -> Vec<Prediction> {
    let loaded = eval::input::load_recording_and_results(&in_crate(FIXTURE), results)
        .expect("the evaluator reads the results file");
    loaded
        .images
        .into_iter()
        .flat_map(|image| image.predictions)
        .collect()
}

/// Per object: [rotation degrees, translation mm, size mm] from the float
/// pose to the int8 one, by the evaluator's pose errors (for bottle, bowl
/// and can the angle between the y axes). The two runs must give the same
/// objects.
fn differences(float: &[Prediction], int8: &[Prediction]) -> Vec<[f64; 3]> {
    assert_eq!(float.len(), int8.len(), "objects");
    float
        .iter()
        .zip(int8)
        .map(|(p, q)| {
            assert_eq!(p.category, q.category);
            let (a, b) = (
                p.placement.expect("a finite pose"),
                q.placement.expect("a finite pose"),
            );
            let (degrees, centimetres) = eval::pose_errors(&b, &a, p.category.is_symmetric(true));
            let d = a.extent - b.extent;
            let size = [d.x, d.y, d.z].iter().fold(0.0, |m: f64, v| m.max(v.abs()));
            [degrees, 10.0 * centimetres, 1000.0 * size]
        })
        .collect()
}

/// Median and largest of each measure.
fn statistics(differences: &[[f64; 3]]) -> [(f64, f64); 3] {
    std::array::from_fn(|k| {
        let mut v: Vec<f64> = differences.iter().map(|d| d[k]).collect();
        v.sort_by(f64::total_cmp);
        (v[v.len() / 2], v[v.len() - 1])
    })
}

/// What exceeds [`TOLERANCE`], one line each; empty when nothing does.
fn exceeded(differences: &[[f64; 3]]) -> Vec<String> {
    statistics(differences)
        .iter()
        .zip(TOLERANCE)
        .filter(|((median, largest), (_, m, l))| median > m || largest > l)
        .map(|((median, largest), (what, m, l))| {
            format!("{what}: median {median:.3} (at most {m}), largest {largest:.3} (at most {l})")
        })
        .collect()
}

/// The float model's predictions of the fixture and its eight columns,
/// made once for both tests.
fn float_run() -> &'static (Vec<Prediction>, [f64; 8]) {
    static RUN: OnceLock<(Vec<Prediction>, [f64; 8])> = OnceLock::new();
    RUN.get_or_init(|| {
        let tmp = tempfile::tempdir().expect("tempdir");
        let (file, summary) = fixture_results(Path::new(FLOAT), tmp.path());
        assert_eq!(summary.skips.objects(), 0, "{}", summary.describe());
        (predictions(&file), fixture_columns(&file))
    })
}

#[test]
fn pipeline_int8_poses_stay_within_the_test_splits_differences_of_float() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let (float, f) = float_run();
    let (int8_file, summary) = fixture_results(Path::new(INT8), tmp.path());
    assert_eq!(summary.skips.objects(), 0, "{}", summary.describe());
    let d = differences(float, &predictions(&int8_file));
    assert!(d.len() >= 30, "{} objects", d.len());
    let over = exceeded(&d);
    assert!(over.is_empty(), "int8 against float: {over:#?}");
    eprintln!(
        "int8 against float, {} objects, (median, largest) of rotation (degrees), \
         translation and size (mm): {:.3?}",
        d.len(),
        statistics(&d)
    );

    let q = fixture_columns(&int8_file);
    for (k, (a, b)) in f.iter().zip(q).enumerate() {
        assert!(
            b >= a - COLUMN_DROP,
            "column {k}: int8 {b:.1}, float {a:.1}; all: float {f:.1?}, int8 {q:.1?}"
        );
    }
}

/// The int8 model with the weight scale of its `nth` convolution scaled
/// by `factor`, written to `dir`.
fn with_weight_scale(dir: &Path, nth: usize, factor: f32) -> PathBuf {
    let mut proto: ModelProto = tract_onnx::onnx()
        .proto_model_for_path(in_crate(INT8))
        .expect("the int8 model");
    let graph = proto.graph.as_mut().expect("a graph");
    let conv = graph
        .node
        .iter()
        .filter(|n| n.op_type == "QLinearConv")
        .nth(nth)
        .expect("enough convolutions");
    // QLinearConv's inputs: x, x_scale, x_zero_point, w, w_scale, ...
    let scale = conv.input[4].clone();
    let init = graph
        .initializer
        .iter_mut()
        .find(|t| t.name == scale)
        .expect("the weight scale");
    if init.float_data.is_empty() {
        let bytes: Vec<u8> = init
            .raw_data
            .chunks_exact(4)
            .flat_map(|b| (f32::from_le_bytes([b[0], b[1], b[2], b[3]]) * factor).to_le_bytes())
            .collect();
        init.raw_data = bytes;
    } else {
        init.float_data.iter_mut().for_each(|v| *v *= factor);
    }
    let path = dir.join("corrupted-int8.onnx");
    std::fs::write(&path, proto.encode_to_vec()).expect("write");
    path
}

#[test]
fn pipeline_int8_with_a_doubled_weight_scale_fails_the_check() {
    let tmp = tempfile::tempdir().expect("tempdir");
    // The main estimator's first convolution (the 67th in graph order):
    // its output reaches the pose in a few layers.
    let corrupted = with_weight_scale(tmp.path(), 66, 2.0);
    let (file, _) = fixture_results(&corrupted, tmp.path());
    let over = exceeded(&differences(&float_run().0, &predictions(&file)));
    assert!(!over.is_empty(), "a doubled scale passed the check");
    eprintln!("a doubled weight scale fails the check: {over:#?}");
}
