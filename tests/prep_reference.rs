//! The Rust input preparation (src/prep.rs) against its numpy restatement
//! (training/prep.py), which wrote tests/fixtures/prep/ with
//! `python -m training.prep`: 100 random clouds (grid ties, duplicate
//! points, tight clusters) with their PointNet++ indices, and objects of
//! the fixture recording (its instances, and rectangles at the image
//! borders, over the 440 px cap, with fewer than N and with 16 or fewer
//! pixels) with every input. Indices, `choose` and crops must be
//! identical; points and weights within 1e-6.

use std::path::{Path, PathBuf};

use istnet_edge::annotation::{Annotation, BACKGROUND};
use istnet_edge::dataset::read_npy;
use istnet_edge::frame::Frame;
use istnet_edge::prep::{Level, PointNetIndices, Prep, PrepConfig, Skip};
use istnet_edge::recording::Recording;
use istnet_edge::sim::rng::Rng;

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/prep")
}

/// One `.npy` array of the fixture as u32 or f32 values, with its shape.
struct Array {
    shape: Vec<usize>,
    bytes: Vec<u8>,
    dtype: String,
}

impl Array {
    fn load(name: &str) -> Array {
        let path = fixture_dir().join(format!("{name}.npy"));
        let (dtype, shape, bytes) =
            read_npy(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        Array {
            shape,
            bytes,
            dtype,
        }
    }

    /// The values of entry `i` (the first axis).
    fn row_u32(&self, i: usize) -> Vec<u32> {
        let per: usize = self.shape[1..].iter().product();
        match self.dtype.as_str() {
            "<u2" => self.bytes[i * per * 2..(i + 1) * per * 2]
                .chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]) as u32)
                .collect(),
            "<u4" => self.bytes[i * per * 4..(i + 1) * per * 4]
                .chunks_exact(4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            "|u1" => self.bytes[i * per..(i + 1) * per]
                .iter()
                .map(|&b| b as u32)
                .collect(),
            other => panic!("{other} is not an integer type"),
        }
    }

    fn row_f32(&self, i: usize) -> Vec<f32> {
        assert_eq!(self.dtype, "<f4");
        let per: usize = self.shape[1..].iter().product();
        self.bytes[i * per * 4..(i + 1) * per * 4]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    }
}

fn levels(value: &serde_json::Value) -> Vec<Level> {
    value
        .as_array()
        .expect("levels")
        .iter()
        .map(|l| Level {
            npoint: l[0].as_u64().expect("npoint") as usize,
            radii: l[1]
                .as_array()
                .expect("radii")
                .iter()
                .filter_map(|r| r.as_f64())
                .collect(),
            nsamples: l[2]
                .as_array()
                .expect("nsamples")
                .iter()
                .filter_map(|k| k.as_u64().map(|k| k as usize))
                .collect(),
        })
        .collect()
}

fn cases() -> serde_json::Value {
    let path = fixture_dir().join("cases.json");
    let text = std::fs::read_to_string(&path).expect("cases.json");
    serde_json::from_str(&text).expect("cases.json parses")
}

fn assert_close(what: &str, got: &[f32], want: &[f32], tolerance: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= tolerance, "{what}[{i}]: {g} against {w}");
    }
}

/// Compares every index of `idx` with row `row` of the fixture's arrays
/// named `prefix...`.
fn assert_indices(prefix: &str, row: usize, idx: &PointNetIndices, what: &str) {
    for l in 0..idx.levels().len() {
        let want = Array::load(&format!("{prefix}sa{l}_centroids")).row_u32(row);
        assert_eq!(idx.centroids(l), &want[..], "{what}: level {l} centroids");
        for s in 0..idx.levels()[l].nsamples.len() {
            let want = Array::load(&format!("{prefix}sa{l}_group{s}")).row_u32(row);
            assert_eq!(
                idx.group(l, s),
                &want[..],
                "{what}: level {l} scale {s} groups"
            );
        }
        let want = Array::load(&format!("{prefix}fp{l}_nn_idx")).row_u32(row);
        assert_eq!(idx.nn_idx(l), &want[..], "{what}: step {l} neighbours");
        let want = Array::load(&format!("{prefix}fp{l}_nn_weight")).row_f32(row);
        assert_close(
            &format!("{what}: step {l} weights"),
            idx.nn_weight(l),
            &want,
            1e-6,
        );
    }
}

#[test]
fn indices_of_random_clouds_match_the_reference() {
    let manifest = cases();
    let levels = levels(&manifest["cloud_levels"]);
    let points = Array::load("cloud_points");
    let n = points.shape[1];
    let mut idx = PointNetIndices::new(n, &levels);
    let clouds = manifest["clouds"].as_u64().expect("clouds") as usize;
    assert!(clouds >= 100);
    for c in 0..clouds {
        let flat = points.row_f32(c);
        let cloud: Vec<[f32; 3]> = flat.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect();
        idx.compute(&cloud);
        assert_indices("cloud_", c, &idx, &format!("cloud {c}"));
    }
}

#[test]
fn objects_of_the_recording_match_the_reference() {
    let manifest = cases();
    let recording_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sim_test_8");
    let mut rec = Recording::open(&recording_dir).expect("fixture recording");
    let mut prep = Prep::new(PrepConfig::edge());
    assert_eq!(prep.config().levels, levels(&manifest["object_levels"]));
    let (choose_window, choose) = (
        Array::load("object_choose_window"),
        Array::load("object_choose"),
    );
    let (points, crops) = (Array::load("object_points"), Array::load("object_crop_u8"));
    let rgb = Array::load("object_rgb");
    let indexed = manifest["indexed_objects"]
        .as_u64()
        .expect("indexed_objects") as usize;
    let mut frame = Frame::new(rec.info.intrinsics);
    let mut ann = Annotation::default();
    let (mut prepared, mut skipped, mut capped, mut few) = (0, 0, 0, 0);
    for (c, case) in manifest["cases"]
        .as_array()
        .expect("cases")
        .iter()
        .enumerate()
    {
        let what = format!("case {c} {case}");
        rec.read_frame(
            case["frame"].as_u64().expect("frame") as u32,
            &mut frame,
            &mut ann,
        )
        .expect("frame");
        let mut mask = ann.mask.clone();
        if let Some(rect) = case["rect"].as_array() {
            let r: Vec<usize> = rect
                .iter()
                .filter_map(|v| v.as_u64().map(|v| v as usize))
                .collect();
            mask.fill(BACKGROUND);
            for row in r[0]..r[0] + r[2] {
                mask[row * 640 + r[1]..row * 640 + r[1] + r[3]].fill(1);
            }
        }
        let id = case["instance"].as_u64().expect("instance") as u8;
        let mut rng = Rng::new(case["seed"].as_u64().expect("seed"));
        let got = prep.prepare(&frame, &mask, id, &mut rng);
        if case.get("skip").is_some() {
            assert!(
                matches!(got, Err(Skip::TooFewPixels { .. })),
                "{what}: {got:?}"
            );
            skipped += 1;
            continue;
        }
        let window = got.unwrap_or_else(|e| panic!("{what}: skipped: {e}"));
        let want: Vec<usize> = case["window"]
            .as_array()
            .expect("window")
            .iter()
            .filter_map(|v| v.as_u64().map(|v| v as usize))
            .collect();
        assert_eq!(
            [window.top, window.left, window.side],
            want[..],
            "{what}: window"
        );
        let row = case["row"].as_u64().expect("row") as usize;
        assert_eq!(
            prep.choose_window(),
            &choose_window.row_u32(row)[..],
            "{what}: choose in the window"
        );
        assert_eq!(prep.choose(), &choose.row_u32(row)[..], "{what}: choose");
        let flat: Vec<f32> = prep.points().iter().flatten().copied().collect();
        assert_close(
            &format!("{what}: points"),
            &flat,
            &points.row_f32(row),
            1e-6,
        );
        let crop: Vec<u32> = prep.crop_u8().iter().map(|&v| v as u32).collect();
        assert_eq!(crop, crops.row_u32(row), "{what}: crop");
        if row == 0 {
            assert_close(
                &format!("{what}: normalised crop"),
                prep.rgb(),
                &rgb.row_f32(0),
                1e-6,
            );
        }
        if row < indexed {
            assert_indices("object_", row, prep.indices(), &what);
        }
        let valid = prep.choose_window().len();
        let mut distinct = prep.choose_window().to_vec();
        distinct.sort_unstable();
        distinct.dedup();
        few += (distinct.len() < valid) as usize;
        capped += (window.side == 440) as usize;
        prepared += 1;
    }
    // The fixture holds each kind of case the module doc names.
    assert!(
        prepared >= 10 && skipped >= 1 && capped >= 1 && few >= 1,
        "prepared {prepared}, skipped {skipped}, capped {capped}, with replacement {few}"
    );
}
