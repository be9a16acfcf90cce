//! `istnet record` end to end on the simulator and the replay source, its
//! output read back by the recording reader and compared with what the
//! same frames look like written by `istnet sim` or in the fixture; bad
//! sources are named; `istnet devices` says what this build can see.

use std::path::Path;
use std::process::Command;

use istnet_edge::annotation::Annotation;
use istnet_edge::frame::Frame;
use istnet_edge::recording::Recording;

mod common;

/// `diff -r` of two recordings, recording.json aside (its provenance says
/// how each was made).
fn same_files(a: &Path, b: &Path) -> bool {
    Command::new("diff")
        .args(["-r", "-x", "recording.json"])
        .arg(a)
        .arg(b)
        .status()
        .expect("diff")
        .success()
}

fn read_back(dir: &Path) -> (u32, usize) {
    let mut rec = Recording::open(dir).expect("recording reads back");
    let mut frame = Frame::new(rec.info.intrinsics);
    let mut ann = Annotation::default();
    let mut instances = 0;
    for i in 0..rec.len() {
        rec.read_frame(i, &mut frame, &mut ann)
            .expect("frame reads back");
        assert!(ann.is_known(), "frame {i}: mask missing");
        instances += ann.instances.len();
    }
    (rec.len(), instances)
}

#[test]
fn recording_the_simulator_matches_istnet_sim() {
    let dir = tempfile::tempdir().expect("tempdir");
    let recorded = dir.path().join("recorded");
    let rendered = dir.path().join("rendered");
    let (ok, out, err) = common::run(&[
        "record",
        "--source",
        "sim:5",
        "--out",
        recorded.to_str().unwrap(),
        "--frames",
        "6",
    ]);
    assert!(ok, "{err}");
    assert!(
        out.contains("wrote 6 frames") && out.contains("0 dropped"),
        "{out}"
    );
    let (ok, _, err) = common::run(&[
        "sim",
        "--out",
        rendered.to_str().unwrap(),
        "--frames",
        "6",
        "--seed",
        "5",
    ]);
    assert!(ok, "{err}");
    assert!(same_files(&recorded, &rendered));
    let (frames, instances) = read_back(&recorded);
    assert_eq!(frames, 6);
    assert!(instances >= 6 * 3);
    let info = Recording::open(&recorded).unwrap().info;
    assert_eq!(info.provenance.source, "sim");
    assert_eq!(info.provenance.seed, Some(5));
}

#[test]
fn recording_a_replay_reproduces_the_recording() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out_dir = dir.path().join("copy");
    let (ok, out, err) = common::run(&[
        "record",
        "--source",
        "replay:tests/fixtures/sim_test_8",
        "--out",
        out_dir.to_str().unwrap(),
        "--frames",
        "100",
    ]);
    assert!(ok, "{err}");
    // The replay ends after its 8 frames.
    assert!(out.contains("wrote 8 frames"), "{out}");
    assert!(same_files(&out_dir, Path::new("tests/fixtures/sim_test_8")));
    assert_eq!(read_back(&out_dir).0, 8);
}

#[test]
fn recording_for_a_duration() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out_dir = dir.path().join("timed");
    let (ok, out, err) = common::run(&[
        "record",
        "--source",
        "sim",
        "--out",
        out_dir.to_str().unwrap(),
        "--seconds",
        "3",
    ]);
    assert!(ok, "{err}");
    let frames = Recording::open(&out_dir).expect("reads back").len();
    // Paced at 30 fps: at least one frame (qemu, on a loaded machine,
    // has taken over a second to render the first), at most the 90 the
    // clock allows plus the pool's 4 in flight.
    assert!((1..=94).contains(&frames), "{frames} frames\n{out}");
}

#[test]
fn bad_sources_are_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out_dir = dir.path().join("x");
    let out = out_dir.to_str().unwrap();
    for (source, expected) in [
        ("replay:/nonexistent", "/nonexistent/recording.json"),
        ("replay:", "expected replay:DIR"),
        ("sim:abc", "seed \"abc\" is not a number"),
        (
            "usb0",
            "expected sim[:SEED], replay:DIR, realsense[:SERIAL] or oak[:MXID]",
        ),
        ("realsense", "realsense"),
        ("oak:14442C10", "oak"),
    ] {
        let (ok, _, err) =
            common::run(&["record", "--source", source, "--out", out, "--frames", "1"]);
        assert!(!ok, "{source} accepted");
        assert!(err.contains(expected), "{source}: {err}");
        assert!(!err.contains("panicked"), "{source}: {err}");
    }
    let (ok, _, err) = common::run(&[
        "record", "--source", "sim", "--out", out, "--frames", "1", "--width", "1280",
    ]);
    assert!(!ok && err.contains("renders 640x480"), "{err}");
}

#[test]
fn devices_lists_what_this_build_can_see() {
    let (ok, out, err) = common::run(&["devices"]);
    assert!(ok, "{err}");
    assert!(out.contains("sim[:SEED], replay:DIR"), "{out}");
    if cfg!(not(any(feature = "realsense", feature = "oak"))) {
        assert!(out.contains("without camera drivers"), "{out}");
    }
}
