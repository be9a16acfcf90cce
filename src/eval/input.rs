//! Evaluation inputs (docs/EVALUATION.md): predictions as JSON lines against
//! the ground truth of a recording, or one JSON list of images that carry
//! both their ground truth and their predictions.
//!
//! Every error names where it is (file, line or image, and the field). A
//! prediction whose pose has a non-finite number (`NaN`, `Infinity`, as
//! Python's `json` writes them, or `null`) is kept as a miss and reported as
//! a warning; everything else that is wrong is an error.

use std::collections::HashMap;
use std::path::Path;

use serde_json::Value;

use super::{BoxPose, GroundTruth, Image, Prediction};
use crate::math::{Mat3, Vec3};
use crate::pose::Category;
use crate::recording::{Recording, RecordingError};

/// Largest `|RᵀR − I|` entry accepted for a rotation (float32-written
/// rotations are good to about 1e-7).
pub const ORTHONORMALITY_TOLERANCE: f64 = 1e-4;

/// An input error: where, and what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error("{}: {error}", path.display())]
    Io {
        path: std::path::PathBuf,
        error: std::io::Error,
    },
    #[error("{location}: {what}")]
    Invalid { location: String, what: String },
}

fn invalid(location: impl Into<String>, what: impl Into<String>) -> InputError {
    InputError::Invalid {
        location: location.into(),
        what: what.into(),
    }
}

/// Images ready to score, and the warnings met on the way.
#[derive(Debug, Default)]
pub struct Loaded {
    pub images: Vec<Image>,
    pub warnings: Vec<String>,
}

/// Ground truth from a recording's labels (one image per frame, id = the
/// frame's file prefix `NNNN`), predictions from the JSON-lines file
/// `results`. Frames without a results line have no predictions.
pub fn load_recording_and_results(gt_dir: &Path, results: &Path) -> Result<Loaded, InputError> {
    let recording = Recording::open(gt_dir)?;
    let mut images = Vec::with_capacity(recording.len() as usize);
    for index in 0..recording.len() {
        let label = recording.read_label(index)?.ok_or_else(|| {
            invalid(
                gt_dir.display().to_string(),
                format!(
                    "frame {index} has no labels ({index:04}_label.json): a recording without \
                     ground truth cannot be scored"
                ),
            )
        })?;
        let ground_truth = label
            .instances
            .iter()
            .filter_map(|inst| {
                let pose = inst.pose()?;
                Some(GroundTruth {
                    category: pose.category,
                    placement: BoxPose::from_pose(&pose),
                    symmetric: inst.is_symmetric(),
                })
            })
            .collect();
        images.push(Image {
            id: format!("{index:04}"),
            ground_truth,
            predictions: Vec::new(),
        });
    }
    let text = read_text(results)?;
    let warnings = attach_results(&mut images, &text, &results.display().to_string())?;
    Ok(Loaded { images, warnings })
}

/// Parses JSON-lines results `text` (named `name` in messages) and adds
/// each line's predictions to `images[frame]`; returns the warnings.
pub fn attach_results(
    images: &mut [Image],
    text: &str,
    name: &str,
) -> Result<Vec<String>, InputError> {
    let mut warnings = Vec::new();
    let mut seen: HashMap<usize, usize> = HashMap::new();
    for (n, line) in text.lines().enumerate() {
        let line_no = n + 1;
        if line.trim().is_empty() {
            continue;
        }
        let at = format!("{name} line {line_no}");
        let value: Value = serde_json::from_str(&python_literals_to_null(line))
            .map_err(|e| invalid(&at, format!("malformed JSON: {e}")))?;
        let obj = object(&value, "line").map_err(|w| invalid(&at, w))?;
        let index = frame_index(obj.get("image"), images.len()).map_err(|w| invalid(&at, w))?;
        if let Some(first) = seen.insert(index, line_no) {
            return Err(invalid(
                &at,
                format!("image {index} already has predictions on line {first}"),
            ));
        }
        let preds = field(obj, "predictions")
            .and_then(|v| array(v, "predictions"))
            .map_err(|w| invalid(&at, w))?;
        for (k, p) in preds.iter().enumerate() {
            let path = format!("predictions[{k}]");
            let (pred, warning) = parse_prediction(p, &path).map_err(|w| invalid(&at, w))?;
            if let Some(w) = warning {
                warnings.push(format!("{at}: {w}"));
            }
            images[index].predictions.push(pred);
        }
    }
    let missing = images.len() - seen.len();
    if missing > 0 {
        warnings.push(format!(
            "{name}: {missing} of {} images have no predictions line (scored as images without \
             predictions)",
            images.len()
        ));
    }
    Ok(warnings)
}

/// A JSON list of images, each `{"image"?, "gt": [...], "pred": [...]}`.
pub fn load_combined(path: &Path) -> Result<Loaded, InputError> {
    let text = read_text(path)?;
    parse_combined(&text, &path.display().to_string())
}

/// [`load_combined`] on text; `name` is used in messages.
pub fn parse_combined(text: &str, name: &str) -> Result<Loaded, InputError> {
    let value: Value = serde_json::from_str(&python_literals_to_null(text))
        .map_err(|e| invalid(name, format!("malformed JSON: {e}")))?;
    let list = array(&value, "the file").map_err(|w| invalid(name, w))?;
    let mut loaded = Loaded::default();
    for (i, entry) in list.iter().enumerate() {
        let at = format!("{name} images[{i}]");
        let obj = object(entry, "image entry").map_err(|w| invalid(&at, w))?;
        let id = match obj.get("image") {
            None => i.to_string(),
            Some(Value::String(s)) => s.clone(),
            Some(Value::Number(n)) => n.to_string(),
            Some(_) => return Err(invalid(&at, "image: expected a string or a number")),
        };
        let at = format!("{name} images[{i}] ({id})");
        let mut image = Image {
            id,
            ..Image::default()
        };
        let gts = field(obj, "gt")
            .and_then(|v| array(v, "gt"))
            .map_err(|w| invalid(&at, w))?;
        for (k, g) in gts.iter().enumerate() {
            let gt = parse_ground_truth(g, &format!("gt[{k}]")).map_err(|w| invalid(&at, w))?;
            image.ground_truth.push(gt);
        }
        let preds = field(obj, "pred")
            .and_then(|v| array(v, "pred"))
            .map_err(|w| invalid(&at, w))?;
        for (k, p) in preds.iter().enumerate() {
            let (pred, warning) =
                parse_prediction(p, &format!("pred[{k}]")).map_err(|w| invalid(&at, w))?;
            if let Some(w) = warning {
                loaded.warnings.push(format!("{at}: {w}"));
            }
            image.predictions.push(pred);
        }
        loaded.images.push(image);
    }
    Ok(loaded)
}

fn read_text(path: &Path) -> Result<String, InputError> {
    std::fs::read_to_string(path).map_err(|error| InputError::Io {
        path: path.to_path_buf(),
        error,
    })
}

/// Replaces the bare tokens `NaN`, `Infinity` and `-Infinity` (outside
/// strings) with `null`, so that files written by Python's `json` parse.
pub fn python_literals_to_null(text: &str) -> std::borrow::Cow<'_, str> {
    if !text.contains("NaN") && !text.contains("Infinity") {
        return std::borrow::Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len());
    let mut in_string = false;
    let mut escaped = false;
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if in_string {
            if escaped {
                escaped = false;
            } else if c == '\\' {
                escaped = true;
            } else if c == '"' {
                in_string = false;
            }
        } else if c == '"' {
            in_string = true;
        } else if let Some(token) = ["NaN", "Infinity", "-Infinity"]
            .into_iter()
            .find(|t| rest.starts_with(t))
        {
            out.push_str("null");
            rest = &rest[token.len()..];
            continue;
        }
        out.push(c);
        rest = &rest[c.len_utf8()..];
    }
    std::borrow::Cow::Owned(out)
}

fn field<'a>(obj: &'a serde_json::Map<String, Value>, name: &str) -> Result<&'a Value, String> {
    obj.get(name)
        .ok_or_else(|| format!("missing field `{name}`"))
}

fn object<'a>(v: &'a Value, what: &str) -> Result<&'a serde_json::Map<String, Value>, String> {
    v.as_object()
        .ok_or_else(|| format!("{what}: expected a JSON object"))
}

fn array<'a>(v: &'a Value, what: &str) -> Result<&'a Vec<Value>, String> {
    v.as_array()
        .ok_or_else(|| format!("{what}: expected a JSON list"))
}

/// The recording frame an `image` value names: a number or a string of
/// digits (the file prefix, `"0003"`), below `frames`.
fn frame_index(v: Option<&Value>, frames: usize) -> Result<usize, String> {
    let n = match v {
        None => return Err("missing field `image`".into()),
        Some(Value::Number(n)) => n.as_u64(),
        Some(Value::String(s)) if !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()) => {
            s.parse::<u64>().ok()
        }
        Some(_) => None,
    };
    match n {
        Some(n) if (n as usize) < frames => Ok(n as usize),
        _ => Err(format!(
            "image: expected a frame number of the recording (0..{frames}), got {}",
            v.map_or_else(String::new, Value::to_string)
        )),
    }
}

/// A number; `None` for `null` (a non-finite value in the file).
fn number(v: Option<&Value>, path: &str) -> Result<Option<f64>, String> {
    match v {
        None => Err(format!("missing field `{path}`")),
        Some(Value::Null) => Ok(None),
        Some(v) => v
            .as_f64()
            .map(Some)
            .ok_or_else(|| format!("{path}: expected a number, got {v}")),
    }
}

/// A list of `n` numbers; `Ok(None)` when any is non-finite.
fn numbers<const N: usize>(v: Option<&Value>, path: &str) -> Result<Option<[f64; N]>, String> {
    let v = v.ok_or_else(|| format!("missing field `{path}`"))?;
    let list = v
        .as_array()
        .filter(|l| l.len() == N)
        .ok_or_else(|| format!("{path}: expected a list of {N} numbers, got {v}"))?;
    let mut out = [0.0; N];
    let mut finite = true;
    for (i, x) in list.iter().enumerate() {
        match number(Some(x), &format!("{path}[{i}]"))? {
            Some(x) if x.is_finite() => out[i] = x,
            _ => finite = false,
        }
    }
    Ok(finite.then_some(out))
}

/// A matrix of `R` rows of `C` numbers; `Ok(None)` when any is non-finite.
fn matrix<const R: usize, const C: usize>(
    v: Option<&Value>,
    path: &str,
) -> Result<Option<[[f64; C]; R]>, String> {
    let v = v.ok_or_else(|| format!("missing field `{path}`"))?;
    let rows = v
        .as_array()
        .filter(|l| l.len() == R)
        .ok_or_else(|| format!("{path}: expected {R} rows of {C} numbers"))?;
    let mut out = [[0.0; C]; R];
    let mut finite = true;
    for (i, row) in rows.iter().enumerate() {
        match numbers::<C>(Some(row), &format!("{path}[{i}]"))? {
            Some(r) => out[i] = r,
            None => finite = false,
        }
    }
    Ok(finite.then_some(out))
}

fn category(obj: &serde_json::Map<String, Value>, path: &str) -> Result<Category, String> {
    match obj.get("category") {
        None => Err(format!("{path}: missing field `category`")),
        Some(Value::String(s)) => Category::from_name(s).ok_or_else(|| {
            format!(
                "{path}.category: unknown category \"{s}\" (expected one of bottle, bowl, \
                 camera, can, laptop, mug)"
            )
        }),
        Some(Value::Number(n)) => n
            .as_u64()
            .filter(|&id| id <= u8::MAX as u64)
            .and_then(|id| Category::from_nocs_class_id(id as u8))
            .ok_or_else(|| format!("{path}.category: NOCS class id {n} is not 1..6")),
        Some(v) => Err(format!(
            "{path}.category: expected a name or a class id, got {v}"
        )),
    }
}

/// The box of an object, from `rotation` + `translation` + `size` or from
/// `sRT` + `scales`. `Ok(None)` when a number is non-finite; `Err` for
/// missing or malformed fields, a matrix that is not a (scaled) rotation,
/// or a size that is not positive.
fn placement(obj: &serde_json::Map<String, Value>, path: &str) -> Result<Option<BoxPose>, String> {
    let p = |name: &str| format!("{path}.{name}");
    let has_pose = obj.contains_key("rotation");
    let has_srt = obj.contains_key("sRT");
    let b = match (has_pose, has_srt) {
        (true, true) => {
            return Err(format!(
                "{path}: both `rotation` and `sRT`; give one pose form"
            ))
        }
        (false, false) => {
            return Err(format!(
                "{path}: missing field `rotation` (with `translation`, `size`) or `sRT` (with \
                 `scales`)"
            ))
        }
        (true, false) => {
            let r = matrix::<3, 3>(obj.get("rotation"), &p("rotation"))?;
            let t = numbers::<3>(obj.get("translation"), &p("translation"))?;
            let s = numbers::<3>(obj.get("size"), &p("size"))?;
            let (Some(r), Some(t), Some(s)) = (r, t, s) else {
                return Ok(None);
            };
            BoxPose {
                linear: Mat3::from_rows(r),
                translation: Vec3::from_array(t),
                extent: Vec3::from_array(s),
            }
        }
        (false, true) => {
            let m = matrix::<4, 4>(obj.get("sRT"), &p("sRT"))?;
            let s = numbers::<3>(obj.get("scales"), &p("scales"))?;
            let (Some(m), Some(s)) = (m, s) else {
                return Ok(None);
            };
            if m[3] != [0.0, 0.0, 0.0, 1.0] {
                return Err(format!(
                    "{}: last row {:?} is not [0, 0, 0, 1]",
                    p("sRT"),
                    m[3]
                ));
            }
            BoxPose {
                linear: Mat3::from_rows([
                    [m[0][0], m[0][1], m[0][2]],
                    [m[1][0], m[1][1], m[1][2]],
                    [m[2][0], m[2][1], m[2][2]],
                ]),
                translation: Vec3::new(m[0][3], m[1][3], m[2][3]),
                extent: Vec3::from_array(s),
            }
        }
    };
    let (rot_name, size_name) = if has_pose {
        ("rotation", "size")
    } else {
        ("sRT", "scales")
    };
    let det = b.linear.det();
    if det <= 0.0 {
        return Err(format!(
            "{}: determinant {det:.3e} is not positive (not a rotation)",
            p(rot_name)
        ));
    }
    let err = b.rotation().orthonormality_error();
    if err > ORTHONORMALITY_TOLERANCE {
        return Err(format!(
            "{}: not orthonormal (largest |RᵀR − I| entry {err:.2e}, tolerance {:.0e})",
            p(rot_name),
            ORTHONORMALITY_TOLERANCE
        ));
    }
    if b.extent.to_array().iter().any(|&v| v <= 0.0) {
        return Err(format!(
            "{}: {:?} is not positive",
            p(size_name),
            b.extent.to_array()
        ));
    }
    Ok(Some(b))
}

fn parse_prediction(v: &Value, path: &str) -> Result<(Prediction, Option<String>), String> {
    let obj = object(v, path)?;
    let category = category(obj, path)?;
    let score = number(obj.get("score"), &format!("{path}.score"))?
        .filter(|s| s.is_finite())
        .ok_or_else(|| format!("{path}.score: not a finite number"))?;
    let placement = placement(obj, path)?;
    let warning = placement
        .is_none()
        .then(|| format!("{path}: non-finite pose number; counted as a miss"));
    Ok((
        Prediction {
            category,
            score,
            placement,
        },
        warning,
    ))
}

fn parse_ground_truth(v: &Value, path: &str) -> Result<GroundTruth, String> {
    let obj = object(v, path)?;
    let category = category(obj, path)?;
    let placement = placement(obj, path)?
        .ok_or_else(|| format!("{path}: non-finite number in a ground-truth pose"))?;
    // The published ground-truth pickles store 0 or 1.
    let handle_visible = match obj.get("handle_visible") {
        Some(Value::Bool(b)) => Some(*b),
        Some(Value::Number(n)) if n.as_u64() == Some(0) => Some(false),
        Some(Value::Number(n)) if n.as_u64() == Some(1) => Some(true),
        None => None,
        Some(v) => {
            return Err(format!(
                "{path}.handle_visible: expected true, false, 0 or 1, got {v}"
            ))
        }
    };
    let handle_visible = match (category, handle_visible) {
        (Category::Mug, None) => {
            return Err(format!(
                "{path}: missing field `handle_visible` (required for mugs: it decides symmetry)"
            ))
        }
        (_, h) => h.unwrap_or(true),
    };
    Ok(GroundTruth {
        category,
        placement,
        symmetric: category.is_symmetric(handle_visible),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const IDENTITY: &str = "[[1,0,0],[0,1,0],[0,0,1]]";

    /// An object with `category`, extra fields and a rotation/size pose.
    fn object(category: &str, extra: &str, rotation: &str, size: &str) -> String {
        format!(
            r#"{{"category": {category}, {extra}"rotation": {rotation}, "translation": [0,0,1], "size": {size}}}"#
        )
    }

    fn combined(pred: &str, gt: &str) -> Result<Loaded, InputError> {
        parse_combined(
            &format!(r#"[{{"image": "a", "gt": [{gt}], "pred": [{pred}]}}]"#),
            "t.json",
        )
    }

    fn mug_gt() -> String {
        object(
            "\"mug\"",
            r#""handle_visible": false, "#,
            IDENTITY,
            "[0.1,0.2,0.1]",
        )
    }

    /// The error for prediction `pred` against a valid ground truth.
    fn err(pred: &str) -> String {
        match combined(pred, &mug_gt()) {
            Ok(_) => panic!("{pred} accepted"),
            Err(e) => e.to_string(),
        }
    }

    fn mug(score: &str, rotation: &str, size: &str) -> String {
        object("\"mug\"", &format!(r#""score": {score}, "#), rotation, size)
    }

    #[test]
    fn both_pose_forms_give_the_same_box() {
        let a = combined(&mug("0.5", IDENTITY, "[0.1,0.2,0.1]"), &mug_gt()).unwrap();
        // s = 2: sRT = 2·I, scales = size / 2.
        let b = combined(
            r#"{"category": 6, "score": 0.5, "sRT": [[2,0,0,0],[0,2,0,0],[0,0,2,1],[0,0,0,1]], "scales": [0.05,0.1,0.05]}"#,
            &mug_gt(),
        )
        .unwrap();
        let (pa, pb) = (
            a.images[0].predictions[0].placement.unwrap(),
            b.images[0].predictions[0].placement.unwrap(),
        );
        assert_eq!(pa.corners(), pb.corners());
        assert_eq!(pb.rotation(), Mat3::IDENTITY);
        assert!(a.images[0].ground_truth[0].symmetric);
    }

    #[test]
    fn errors_name_the_place_and_the_field() {
        let size = "[0.1,0.2,0.1]";
        let cases = [
            (
                object("\"mug\"", "", IDENTITY, size),
                vec!["images[0] (a)", "pred[0].score"],
            ),
            (
                object("\"cup\"", r#""score": 1, "#, IDENTITY, size),
                vec!["pred[0].category", "cup"],
            ),
            (
                object("9", r#""score": 1, "#, IDENTITY, size),
                vec!["pred[0].category", "class id 9"],
            ),
            (
                mug("1", "[[1,0,0],[0,2,0],[0,0,1]]", size),
                vec!["pred[0].rotation", "orthonormal"],
            ),
            (
                mug("1", "[[1,0,0],[0,1,0]]", size),
                vec!["pred[0].rotation: expected 3 rows"],
            ),
            (
                mug("1", "[[-1,0,0],[0,1,0],[0,0,1]]", size),
                vec!["pred[0].rotation", "determinant"],
            ),
            (
                mug("1", IDENTITY, "[0.1,0,0.1]"),
                vec!["pred[0].size", "not positive"],
            ),
            (
                mug("NaN", IDENTITY, size),
                vec!["pred[0].score: not a finite number"],
            ),
        ];
        for (pred, expected) in cases {
            let e = err(&pred);
            for x in expected {
                assert!(e.contains(x), "{x:?} not in {e}");
            }
        }
        let no_handle = object("\"mug\"", "", IDENTITY, size);
        let e = combined("", &no_handle).unwrap_err().to_string();
        assert!(e.contains("gt[0]") && e.contains("handle_visible"), "{e}");
        // 0 and 1, as the published pickles hold them, are false and true;
        // 2 is neither.
        for (value, symmetric) in [("0", Some(true)), ("1", Some(false)), ("2", None)] {
            let gt = object(
                "\"mug\"",
                &format!(r#""handle_visible": {value}, "#),
                IDENTITY,
                size,
            );
            match (combined("", &gt), symmetric) {
                (Ok(l), Some(s)) => assert_eq!(l.images[0].ground_truth[0].symmetric, s, "{value}"),
                (Err(e), None) => assert!(
                    e.to_string().contains("expected true, false, 0 or 1"),
                    "{e}"
                ),
                (got, want) => panic!("handle_visible {value}: {got:?}, expected {want:?}"),
            }
        }
        let e = parse_combined(r#"[{"gt": []}]"#, "t.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("images[0]") && e.contains("missing field `pred`"),
            "{e}"
        );
        let e = parse_combined("[{\"gt\": [], \"pred\": [}]", "t.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("t.json") && e.contains("malformed JSON") && e.contains("line 1"),
            "{e}"
        );
    }

    #[test]
    fn non_finite_prediction_is_a_counted_miss_with_a_warning() {
        let pred = r#"{"category": "mug", "score": 0.9, "rotation": [[1,0,0],[0,1,0],[0,0,1]], "translation": [NaN, 0, Infinity], "size": [0.1,0.2,-Infinity]}"#;
        let l = combined(pred, &mug_gt()).unwrap();
        assert_eq!(l.images[0].predictions[0].placement, None);
        assert_eq!(l.warnings.len(), 1);
        assert!(l.warnings[0].contains("pred[0]") && l.warnings[0].contains("miss"));
    }

    #[test]
    fn python_literals_only_outside_strings() {
        assert_eq!(
            python_literals_to_null(r#"{"a": NaN, "b": "NaN \" Infinity", "c": -Infinity}"#),
            r#"{"a": null, "b": "NaN \" Infinity", "c": null}"#
        );
    }
}
