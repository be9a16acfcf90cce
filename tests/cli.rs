//! The `istnet` binary end to end: `sim` writes a recording that `inspect`
//! summarises and draws; bad arguments give a named error and exit 1.
//!
//! For a cross build, `ISTNET_CLI_RUNNER` (set by cross/build.sh) holds the
//! qemu command line that runs the foreign binary.

use std::process::Command;

fn istnet(args: &[&str]) -> (bool, String, String) {
    let bin = env!("CARGO_BIN_EXE_istnet");
    let runner = std::env::var("ISTNET_CLI_RUNNER").unwrap_or_default();
    let mut words = runner.split_whitespace();
    let mut cmd = match words.next() {
        Some(program) => {
            let mut c = Command::new(program);
            c.args(words).arg(bin);
            c
        }
        None => Command::new(bin),
    };
    let out = cmd.args(args).output().expect("run istnet");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn sim_then_inspect() {
    let dir = tempfile::tempdir().expect("tempdir");
    let rec = dir.path().join("rec");
    let rec_s = rec.to_str().expect("utf-8 path");
    let (ok, stdout, stderr) = istnet(&[
        "sim",
        "--out",
        rec_s,
        "--frames",
        "2",
        "--seed",
        "9",
        "--split",
        "test",
        "--intrinsics",
        "camera25",
        "--ir-shadow",
    ]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("wrote 2 frames"), "{stdout}");
    let overlay = dir.path().join("o.png");
    let (ok, stdout, stderr) = istnet(&[
        "inspect",
        rec_s,
        "--frame",
        "1",
        "--overlay",
        overlay.to_str().expect("utf-8"),
    ]);
    assert!(ok, "{stderr}");
    for needle in [
        "frames            2",
        "fx 577.500",
        "bottle",
        "mug",
        "depth validity",
    ] {
        assert!(stdout.contains(needle), "missing {needle:?} in\n{stdout}");
    }
    let png = std::fs::read(&overlay).expect("overlay written");
    assert_eq!(&png[1..4], b"PNG");
}

#[test]
fn bad_arguments_are_reported_with_what_and_where() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("x");
    let out_s = out.to_str().expect("utf-8");
    let (ok, _, stderr) = istnet(&["sim", "--out", out_s, "--intrinsics", "/no/such/k.json"]);
    assert!(!ok);
    assert!(stderr.contains("/no/such/k.json"), "{stderr}");
    let (ok, _, stderr) = istnet(&["inspect", "/no/such/recording"]);
    assert!(!ok);
    assert!(
        stderr.contains("/no/such/recording/recording.json"),
        "{stderr}"
    );
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/sim_test_8");
    let (ok, _, stderr) = istnet(&["inspect", fixture, "--frame", "99", "--overlay", out_s]);
    assert!(!ok);
    assert!(stderr.contains("--frame 99"), "{stderr}");
    let (ok, _, stderr) = istnet(&["sim", "--out", out_s, "--split", "validation"]);
    assert!(!ok);
    assert!(stderr.contains("validation"), "{stderr}");
}

#[test]
fn help_explains_each_command() {
    let (ok, stdout, _) = istnet(&["--help"]);
    assert!(ok);
    assert!(stdout.contains("sim") && stdout.contains("inspect"));
    let (ok, stdout, _) = istnet(&["sim", "--help"]);
    assert!(ok);
    assert!(stdout.contains("--split") && stdout.contains("--intrinsics"));
}
