//! The fixture recording through the pipeline, and what tests read back:
//! results files (`istnet eval`'s format), the evaluator's eight columns
//! on the fixture, and rows of models/MODEL_CARD.md.

// Each test binary that includes this module uses a part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use istnet_edge::camera::{ReplayRate, ReplaySource};
use istnet_edge::estimator::{Estimator, EstimatorOptions, Threads};
use istnet_edge::eval::{self, Grids, IouMode};
use istnet_edge::output::{Outputs, ResultsFile};
use istnet_edge::pipeline::{self, Delivery, Output, PipelineConfig, Summary};
use istnet_edge::segment::{RecordedMasks, Segmenter};

pub const FIXTURE: &str = "tests/fixtures/sim_test_8";
pub const FLOAT: &str = "models/istnet-edge.onnx";
pub const INT8: &str = "models/istnet-edge-int8.onnx";

/// `path` in the crate (an absolute one as it is).
pub fn in_crate(path: impl AsRef<Path>) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

/// The eight columns of the model card's row that starts with `start`.
pub fn card_row(start: &str) -> [f64; 8] {
    let card = std::fs::read_to_string(in_crate("models/MODEL_CARD.md")).expect("model card");
    let line = card
        .lines()
        .find(|l| l.starts_with(start))
        .unwrap_or_else(|| panic!("the card's row {start}"));
    let values: Vec<f64> = line
        .split('|')
        .skip(2)
        .filter_map(|v| v.trim().parse().ok())
        .collect();
    values.try_into().expect("eight columns")
}

/// One pose of a results file: category, rotation, translation, size.
pub type Pose = (String, [[f64; 3]; 3], [f64; 3], [f64; 3]);

pub fn read_results(path: &Path) -> Vec<(u64, Vec<Pose>)> {
    let text = std::fs::read_to_string(path).expect("results file");
    text.lines()
        .map(|line| {
            let v: serde_json::Value = serde_json::from_str(line).expect("a JSON line");
            let image = v["image"].as_u64().expect("image number");
            let poses = v["predictions"]
                .as_array()
                .expect("predictions")
                .iter()
                .map(|p| {
                    let f = |x: &serde_json::Value| x.as_f64().expect("a number");
                    let triple = |x: &serde_json::Value| -> [f64; 3] {
                        let a: Vec<f64> = x.as_array().expect("three").iter().map(f).collect();
                        a.try_into().expect("three")
                    };
                    let r: Vec<[f64; 3]> = p["rotation"]
                        .as_array()
                        .expect("rotation")
                        .iter()
                        .map(triple)
                        .collect();
                    (
                        p["category"].as_str().expect("category").to_string(),
                        r.try_into().expect("3 rows"),
                        triple(&p["translation"]),
                        triple(&p["size"]),
                    )
                })
                .collect();
            (image, poses)
        })
        .collect()
}

/// The fixture through the pipeline with `model` (a path in the crate or
/// absolute), the recorded masks, every frame.
pub fn run_fixture(model: &Path, threads: Threads, outputs: Vec<Box<dyn Output>>) -> Summary {
    run_fixture_with(model, threads, Box::new(RecordedMasks), None, outputs)
}

/// The same with `segmenter`, and the first `frames` frames where given.
pub fn run_fixture_with(
    model: &Path,
    threads: Threads,
    segmenter: Box<dyn Segmenter>,
    frames: Option<u64>,
    outputs: Vec<Box<dyn Output>>,
) -> Summary {
    let options = EstimatorOptions {
        threads,
        ..EstimatorOptions::default()
    };
    let estimator = Estimator::load(&in_crate(model), options)
        .unwrap_or_else(|e| panic!("{}: {e}", model.display()));
    let dir = in_crate(FIXTURE);
    pipeline::run(
        move || ReplaySource::open(&dir, ReplayRate::Unlimited, false).map_err(Into::into),
        segmenter,
        estimator,
        Box::new(Outputs(outputs)),
        PipelineConfig {
            delivery: Delivery::Every,
            max_frames: frames,
            ..PipelineConfig::default()
        },
        Arc::new(AtomicBool::new(false)),
    )
    .expect("the run")
}

/// The fixture through the pipeline with `model` (recorded masks, one
/// thread) into a results file in `dir`: the file and the run's summary.
pub fn fixture_results(model: &Path, dir: &Path) -> (PathBuf, Summary) {
    let stem = model.file_stem().map(|s| s.to_string_lossy().into_owned());
    let path = dir.join(format!("{}.jsonl", stem.unwrap_or_default()));
    let outputs: Vec<Box<dyn Output>> = vec![Box::new(
        ResultsFile::create(path.clone()).expect("results"),
    )];
    let summary = run_fixture(model, Threads::One, outputs);
    (path, summary)
}

/// The evaluator's eight columns (legacy IoU, mean over the categories,
/// in percent) of a results file for the fixture.
pub fn fixture_columns(results: &Path) -> [f64; 8] {
    let loaded = eval::input::load_recording_and_results(&in_crate(FIXTURE), results)
        .expect("the evaluator reads the results file");
    let e = eval::evaluate(&loaded.images, IouMode::Legacy, &Grids::published());
    let mean = &e.mean;
    [
        e.iou_ap(mean, 0.25),
        e.iou_ap(mean, 0.5),
        e.iou_ap(mean, 0.75),
        e.pose_ap(mean, 5.0, 2.0),
        e.pose_ap(mean, 5.0, 5.0),
        e.pose_ap(mean, 10.0, 2.0),
        e.pose_ap(mean, 10.0, 5.0),
        e.pose_ap(mean, 10.0, 10.0),
    ]
    .map(|v| 100.0 * v.expect("a column"))
}
