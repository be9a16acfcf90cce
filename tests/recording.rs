//! Recordings: write then read gives identical frames and labels; the
//! reader rejects damaged files with an error naming the file and the fault.

use std::path::Path;

use istnet_edge::annotation::Annotation;
use istnet_edge::camera::{Rate, SimSource, Source};
use istnet_edge::frame::Frame;
use istnet_edge::recording::{Provenance, Recording, RecordingWriter};
use istnet_edge::sim::shapes::Split;
use istnet_edge::sim::SimConfig;

fn provenance() -> Provenance {
    Provenance {
        source: "sim".into(),
        crate_version: "test".into(),
        generator_version: None,
        seed: Some(7),
        split: Some("test".into()),
        details: None,
    }
}

/// Renders `n` frames into `dir`, returning them as rendered.
fn write_sim(dir: &Path, n: u64) -> Vec<(Frame, Annotation)> {
    let config = SimConfig {
        split: Split::Test,
        ..SimConfig::default()
    };
    let mut src = SimSource::new(config, 7, Some(n), 15.0, Rate::Unlimited);
    let mut w = RecordingWriter::create(dir, src.intrinsics(), 15.0, provenance()).expect("create");
    let mut out = Vec::new();
    let mut frame = Frame::new(src.intrinsics());
    let mut ann = Annotation::default();
    while src.next_frame(&mut frame, &mut ann).expect("render") {
        w.write(&frame, &ann).expect("write");
        out.push((frame.clone(), ann.clone()));
    }
    w.finish().expect("finish");
    out
}

fn read_err(dir: &Path, index: u32) -> String {
    let mut rec = Recording::open(dir).expect("open");
    let mut f = Frame::new(rec.info.intrinsics);
    let mut a = Annotation::default();
    rec.read_frame(index, &mut f, &mut a)
        .expect_err("damaged frame must be rejected")
        .to_string()
}

fn write_gray(path: &Path, w: u32, h: u32, depth: png::BitDepth, data: &[u8]) {
    let file = std::fs::File::create(path).expect("create png");
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(depth);
    let mut wr = enc.write_header().expect("header");
    wr.write_image_data(data).expect("data");
}

#[test]
fn write_then_read_is_identical() {
    let dir = tempfile::tempdir().expect("tempdir");
    let written = write_sim(dir.path(), 3);
    let mut rec = Recording::open(dir.path()).expect("open");
    assert_eq!(rec.len(), 3);
    assert_eq!(rec.info.provenance, provenance());
    let mut f = Frame::new(rec.info.intrinsics);
    let mut a = Annotation::default();
    for (i, (frame, ann)) in written.iter().enumerate() {
        rec.read_frame(i as u32, &mut f, &mut a).expect("read");
        // Compare without printing megabytes of pixels on failure.
        assert!(f == *frame, "frame {i} differs after the round trip");
        assert!(
            a.mask == ann.mask && a.coord == ann.coord,
            "frame {i}: mask or coord differs"
        );
        assert_eq!(a.instances, ann.instances, "frame {i}: labels differ");
    }
}

#[test]
fn truncated_png_is_rejected_with_its_name() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_sim(dir.path(), 1);
    let path = dir.path().join("0000_color.png");
    let bytes = std::fs::read(&path).expect("read");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).expect("truncate");
    let msg = read_err(dir.path(), 0);
    assert!(
        msg.contains("0000_color.png") && msg.contains("truncated or corrupt"),
        "{msg}"
    );
    std::fs::write(&path, &bytes[..20]).expect("truncate header");
    let msg = read_err(dir.path(), 0);
    assert!(
        msg.contains("0000_color.png") && msg.contains("not a readable PNG"),
        "{msg}"
    );
}

#[test]
fn depth_of_wrong_size_or_bit_depth_is_rejected() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_sim(dir.path(), 1);
    let path = dir.path().join("0000_depth.png");
    write_gray(
        &path,
        320,
        240,
        png::BitDepth::Sixteen,
        &vec![0u8; 320 * 240 * 2],
    );
    let msg = read_err(dir.path(), 0);
    assert!(
        msg.contains("0000_depth.png") && msg.contains("320x240"),
        "{msg}"
    );
    write_gray(&path, 640, 480, png::BitDepth::Eight, &vec![0u8; 640 * 480]);
    let msg = read_err(dir.path(), 0);
    assert!(
        msg.contains("0000_depth.png") && msg.contains("16-bit"),
        "{msg}"
    );
}

#[test]
fn mask_id_missing_from_meta_is_rejected() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_sim(dir.path(), 1);
    let meta = dir.path().join("0000_meta.txt");
    let text = std::fs::read_to_string(&meta).expect("meta");
    let first_id: u8 = text
        .split_whitespace()
        .next()
        .and_then(|t| t.parse().ok())
        .expect("id");
    let rest: String = text.lines().skip(1).map(|l| format!("{l}\n")).collect();
    std::fs::write(&meta, rest).expect("write meta");
    let msg = read_err(dir.path(), 0);
    assert!(
        msg.contains("0000_mask.png")
            && msg.contains("0000_meta.txt")
            && msg.contains(&format!("instance id {first_id}")),
        "{msg}"
    );
    std::fs::write(&meta, "1 9 thing\n").expect("write meta");
    let msg = read_err(dir.path(), 0);
    assert!(
        msg.contains("0000_meta.txt") && msg.contains("line 1") && msg.contains("class id"),
        "{msg}"
    );
}

#[test]
fn malformed_or_invalid_label_json_is_rejected() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_sim(dir.path(), 1);
    let label = dir.path().join("0000_label.json");
    let text = std::fs::read_to_string(&label).expect("label");
    std::fs::write(&label, &text[..text.len() / 2]).expect("truncate");
    let msg = read_err(dir.path(), 0);
    assert!(
        msg.contains("0000_label.json") && msg.contains("malformed"),
        "{msg}"
    );
    // A rotation that is not a rotation.
    let mut v: serde_json::Value = serde_json::from_str(&text).expect("json");
    v["instances"][0]["rotation"][0][0] = serde_json::json!(2.0);
    std::fs::write(&label, v.to_string()).expect("write");
    let msg = read_err(dir.path(), 0);
    assert!(
        msg.contains("0000_label.json") && msg.contains("orthonormal"),
        "{msg}"
    );
}

#[test]
fn missing_recording_json_or_frame_is_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_sim(dir.path(), 2);
    std::fs::remove_file(dir.path().join("0001_depth.png")).expect("rm");
    let msg = Recording::open(dir.path())
        .err()
        .expect("missing frame")
        .to_string();
    assert!(
        msg.contains("0001_depth.png") && msg.contains("missing"),
        "{msg}"
    );
    std::fs::write(dir.path().join("recording.json"), "{\"frames\": 2}").expect("write");
    let msg = Recording::open(dir.path())
        .err()
        .expect("bad json")
        .to_string();
    assert!(
        msg.contains("recording.json") && msg.contains("malformed"),
        "{msg}"
    );
}

#[test]
fn frames_without_truth_read_back_without_annotation() {
    let dir = tempfile::tempdir().expect("tempdir");
    write_sim(dir.path(), 1);
    for kind in ["mask.png", "coord.png", "meta.txt", "label.json"] {
        std::fs::remove_file(dir.path().join(format!("0000_{kind}"))).expect("rm");
    }
    let mut rec = Recording::open(dir.path()).expect("open");
    let mut f = Frame::new(rec.info.intrinsics);
    let mut a = Annotation::default();
    rec.read_frame(0, &mut f, &mut a).expect("read");
    assert!(!a.is_known() && a.instances.is_empty());
    assert!(f.depth_validity() > 0.5);
}
