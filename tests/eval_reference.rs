//! The evaluator against the independent numpy restatement of the published
//! REAL275 evaluation (tests/reference/nocs_eval.py): on a random case of
//! 200 images, every AP of every class and of the mean, on the full grids,
//! for the legacy and the corrected IoU, must be bit-identical.
//!
//! Regenerate (numpy in a virtual environment, see tests/reference/):
//! `python tests/reference/nocs_eval.py case --seed 7 --images 200 --out tests/fixtures/eval/random_case.json`
//! `python tests/reference/nocs_eval.py score tests/fixtures/eval/random_case.json --out tests/fixtures/eval/random_case_expected.json`

use std::path::Path;

use istnet_edge::eval::{evaluate, input, Curves, Grids, IouMode};

fn expected() -> serde_json::Value {
    let path = Path::new("tests/fixtures/eval/random_case_expected.json");
    serde_json::from_str(&std::fs::read_to_string(path).expect("expected file")).expect("JSON")
}

/// Compares one curve set; returns (values compared, values different).
fn compare(name: &str, got: &Curves, want: &serde_json::Value) -> (usize, usize) {
    let iou: Vec<f64> = serde_json::from_value(want["iou_ap"].clone()).expect("iou_ap");
    let pose: Vec<Vec<f64>> = serde_json::from_value(want["pose_ap"].clone()).expect("pose_ap");
    let pose: Vec<f64> = pose.into_iter().flatten().collect();
    let got_iou = got.iou.as_ref().expect("class has ground truth");
    let got_pose = got.pose.as_ref().expect("class has ground truth");
    assert_eq!(got_iou.len(), iou.len(), "{name}: IoU grid size");
    assert_eq!(got_pose.len(), pose.len(), "{name}: pose grid size");
    let mut differ = 0;
    for (i, (a, b)) in got_iou.iter().zip(&iou).enumerate() {
        if a.to_bits() != b.to_bits() {
            differ += 1;
            eprintln!("{name} iou[{i}]: {a:e} vs reference {b:e}");
        }
    }
    for (i, (a, b)) in got_pose.iter().zip(&pose).enumerate() {
        if a.to_bits() != b.to_bits() {
            differ += 1;
            eprintln!(
                "{name} pose[{} deg idx, {} cm idx]: {a:e} vs reference {b:e}",
                i / 22,
                i % 22
            );
        }
    }
    (iou.len() + pose.len(), differ)
}

#[test]
fn legacy_and_aabb_match_the_numpy_reference_bit_for_bit() {
    let loaded = input::load_combined(Path::new("tests/fixtures/eval/random_case.json"))
        .expect("case loads");
    assert_eq!(loaded.images.len(), 200);
    let want = expected();
    let grids = Grids::published();
    for mode in [IouMode::Legacy, IouMode::Aabb] {
        let eval = evaluate(&loaded.images, mode, &grids);
        let w = &want[mode.name()];
        let mut total = (0, 0);
        for c in &eval.classes {
            let (n, d) = compare(c.category.name(), &c.curves, &w[c.category.name()]);
            total = (total.0 + n, total.1 + d);
        }
        let (n, d) = compare("mean", &eval.mean, &w["mean"]);
        total = (total.0 + n, total.1 + d);
        assert_eq!(
            total.1, 0,
            "{mode:?}: {} of {} AP values differ",
            total.1, total.0
        );
        // The case is not trivial: the curves span the whole range.
        let mean_iou = eval.mean.iou.as_ref().unwrap();
        assert!(
            mean_iou[25] > 0.3 && mean_iou[90] < 0.2,
            "{mode:?}: {mean_iou:?}"
        );
    }
}
