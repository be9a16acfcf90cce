//! `istnet eval` end to end on the fixture recording: ground truth handed
//! back as predictions scores 100 everywhere, a hand-made 3 cm error moves
//! exactly the columns it should, and bad results files are named by line
//! and field.

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

mod common;

const FIXTURE: &str = "tests/fixtures/sim_test_8";

/// `istnet eval --gt FIXTURE --results RESULTS ARGS...`.
fn eval_fixture(results: &Path, args: &[&str]) -> (bool, String, String) {
    let results = results.to_str().expect("temp paths are UTF-8");
    let mut all = vec!["eval", "--gt", FIXTURE, "--results", results];
    all.extend_from_slice(args);
    common::run(&all)
}

/// One results line per fixture frame: every labelled instance as a
/// prediction with score 1, after `edit` (which may change it).
fn results_from_labels(edit: impl Fn(&mut Value)) -> String {
    let mut text = String::new();
    for i in 0..8 {
        let path = Path::new(FIXTURE).join(format!("{i:04}_label.json"));
        let label: Value =
            serde_json::from_str(&std::fs::read_to_string(path).expect("label")).expect("JSON");
        let mut preds = Vec::new();
        for inst in label["instances"].as_array().expect("instances") {
            if inst["category"].is_null() {
                continue;
            }
            let mut p = json!({
                "category": inst["category"],
                "score": 1.0,
                "rotation": inst["rotation"],
                "translation": inst["translation"],
                "size": inst["size"],
            });
            edit(&mut p);
            preds.push(p);
        }
        text.push_str(&json!({ "image": i, "predictions": preds }).to_string());
        text.push('\n');
    }
    text
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).expect("write");
    path
}

/// The cells of the table row `name`.
fn row(markdown: &str, name: &str) -> Vec<String> {
    let line = markdown
        .lines()
        .find(|l| l.starts_with(&format!("| {name} |")))
        .unwrap_or_else(|| panic!("no row {name} in\n{markdown}"));
    line.split('|')
        .map(str::trim)
        .filter(|c| !c.is_empty())
        .skip(1)
        .map(String::from)
        .collect()
}

#[test]
fn ground_truth_as_predictions_scores_100_in_every_mode() {
    let dir = tempfile::tempdir().expect("tempdir");
    let results = write(dir.path(), "r.jsonl", &results_from_labels(|_| {}));
    let json_path = dir.path().join("ap.json");
    let plots = dir.path().join("plots");
    let (ok, out, err) = eval_fixture(
        &results,
        &[
            "--iou",
            "legacy,aabb,exact",
            "--json",
            json_path.to_str().unwrap(),
            "--plots",
            plots.to_str().unwrap(),
        ],
    );
    assert!(ok, "{err}");
    for mode in ["legacy", "aabb", "exact"] {
        assert!(out.contains(&format!("3D IoU: `{mode}`")), "{out}");
    }
    for name in [
        "bottle", "bowl", "camera", "can", "laptop", "mug", "**mean**",
    ] {
        assert_eq!(row(&out, name), vec!["100.0"; 8], "{name}\n{out}");
    }
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(&json_path).expect("json")).expect("JSON");
    let evals = report["evaluations"].as_array().expect("evaluations");
    assert_eq!(evals.len(), 3);
    let first = &evals[0];
    assert_eq!(first["iou_mode"], "legacy");
    assert_eq!(first["thresholds"]["iou"].as_array().unwrap().len(), 101);
    assert_eq!(
        first["thresholds"]["rotation_deg"]
            .as_array()
            .unwrap()
            .len(),
        62
    );
    assert_eq!(
        first["thresholds"]["translation_cm"]
            .as_array()
            .unwrap()
            .len(),
        22
    );
    let mug = &first["classes"][5];
    assert_eq!(mug["category"], "mug");
    assert_eq!(mug["curves"]["iou_ap"].as_array().unwrap().len(), 101);
    assert_eq!(mug["curves"]["pose_ap"].as_array().unwrap().len(), 62);
    // IoU strictly above the threshold: nothing matches at 1.0.
    assert_eq!(mug["curves"]["iou_ap"][100], 0.0);
    assert_eq!(first["mean"]["table"]["10°5cm"], 1.0);
    for mode in ["legacy", "aabb", "exact"] {
        for kind in ["iou", "rotation", "translation"] {
            let path = plots.join(format!("{mode}_ap_{kind}.png"));
            let decoder = png::Decoder::new(std::io::BufReader::new(
                std::fs::File::open(&path).expect("plot exists"),
            ));
            let info = decoder.read_info().expect("valid PNG");
            assert_eq!((info.info().width, info.info().height), (640, 480));
        }
    }
}

#[test]
fn a_three_centimetre_error_on_cans_moves_only_the_2cm_columns() {
    let dir = tempfile::tempdir().expect("tempdir");
    let results = write(
        dir.path(),
        "r.jsonl",
        &results_from_labels(|p| {
            if p["category"] == "can" {
                let x = p["translation"][0].as_f64().unwrap();
                p["translation"][0] = json!(x + 0.03);
            }
        }),
    );
    let (ok, out, err) = eval_fixture(&results, &["--iou", "exact"]);
    assert!(ok, "{err}");
    let can = row(&out, "can");
    // Columns: 3D25 3D50 3D75 5°2cm 5°5cm 10°2cm 10°5cm 10°10cm.
    assert_eq!(
        &can[3..],
        ["0.0", "100.0", "0.0", "100.0", "100.0"],
        "{out}"
    );
    assert_eq!(row(&out, "bowl"), vec!["100.0"; 8]);
    // Mean of five 100s and one 0.
    assert_eq!(row(&out, "**mean**")[3], "83.3", "{out}");
}

#[test]
fn bad_results_lines_are_named_by_line_and_field() {
    let dir = tempfile::tempdir().expect("tempdir");
    let good = results_from_labels(|_| {});
    let first_line = good.lines().next().unwrap().to_string();
    let pose =
        r#""rotation": [[1,0,0],[0,1,0],[0,0,1]], "translation": [0,0,1], "size": [0.1,0.1,0.1]"#;
    let cases: Vec<(String, &[&str])> = vec![
        (
            format!("{first_line}\n{{\"image\": 1, \"predictions\": [\n"),
            &["line 2", "malformed JSON"],
        ),
        ("{\"image\": 1}\n".into(), &["line 1", "missing field `predictions`"]),
        (
            format!("{{\"image\": 1, \"predictions\": [{{\"category\": \"mug\", {pose}}}]}}\n"),
            &["line 1", "predictions[0].score"],
        ),
        (
            format!("{{\"image\": 1, \"predictions\": [{{\"category\": \"cup\", \"score\": 1, {pose}}}]}}\n"),
            &["line 1", "predictions[0].category", "cup"],
        ),
        (
            "{\"image\": 1, \"predictions\": [{\"category\": \"can\", \"score\": 1, \"rotation\": [[1,0,0],[0,1,0.2],[0,0,1]], \"translation\": [0,0,1], \"size\": [0.1,0.1,0.1]}]}\n".into(),
            &["line 1", "predictions[0].rotation", "orthonormal"],
        ),
        (
            "\n\n{\"image\": 99, \"predictions\": []}\n".to_string(),
            &["line 3", "image", "0..8"],
        ),
        (
            format!("{first_line}\n{first_line}\n"),
            &["line 2", "already has predictions on line 1"],
        ),
    ];
    for (i, (text, expected)) in cases.iter().enumerate() {
        let path = write(dir.path(), &format!("bad{i}.jsonl"), text);
        let (ok, _, err) = eval_fixture(&path, &[]);
        assert!(!ok, "case {i} accepted");
        assert!(err.contains(path.to_str().unwrap()), "case {i}: {err}");
        for e in *expected {
            assert!(err.contains(e), "case {i}: {e:?} not in {err}");
        }
        assert!(!err.contains("panicked"), "case {i}: {err}");
    }
}

#[test]
fn non_finite_prediction_is_a_warned_miss() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Python's json writes NaN as a bare token.
    let text = results_from_labels(|p| {
        if p["category"] == "laptop" {
            p["translation"][1] = json!("NaN-placeholder");
        }
    })
    .replace("\"NaN-placeholder\"", "NaN");
    let results = write(dir.path(), "r.jsonl", &text);
    let (ok, out, err) = eval_fixture(&results, &[]);
    assert!(ok, "{err}");
    assert!(
        err.contains("warning") && err.contains("non-finite") && err.contains("line"),
        "{err}"
    );
    assert!(
        out.contains("with a non-finite pose, counted as misses"),
        "{out}"
    );
    assert_eq!(row(&out, "laptop"), vec!["0.0"; 8], "{out}");
    assert_eq!(row(&out, "camera"), vec!["100.0"; 8], "{out}");
}
