//! The `istnet` binary end to end: `sim` writes a recording that `inspect`
//! summarises and draws; bad arguments give a named error and exit 1.

mod common;

#[test]
fn sim_then_inspect() {
    let dir = tempfile::tempdir().expect("tempdir");
    let rec = dir.path().join("rec");
    let rec_s = rec.to_str().expect("utf-8 path");
    let (ok, stdout, stderr) = common::run(&[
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
    let (ok, stdout, stderr) = common::run(&[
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
    let (ok, _, stderr) = common::run(&["sim", "--out", out_s, "--intrinsics", "/no/such/k.json"]);
    assert!(!ok);
    assert!(stderr.contains("/no/such/k.json"), "{stderr}");
    let (ok, _, stderr) = common::run(&["inspect", "/no/such/recording"]);
    assert!(!ok);
    assert!(
        stderr.contains("/no/such/recording/recording.json"),
        "{stderr}"
    );
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/sim_test_8");
    let (ok, _, stderr) = common::run(&["inspect", fixture, "--frame", "99", "--overlay", out_s]);
    assert!(!ok);
    assert!(stderr.contains("--frame 99"), "{stderr}");
    let (ok, _, stderr) = common::run(&["sim", "--out", out_s, "--split", "validation"]);
    assert!(!ok);
    assert!(stderr.contains("validation"), "{stderr}");
    let (ok, _, stderr) = common::run(&["run", "--model", "/no/such/model.onnx"]);
    assert!(!ok);
    assert!(
        stderr.contains("/no/such/model.onnx") && stderr.contains("cannot read the model"),
        "{stderr}"
    );
    let (ok, _, stderr) = common::run(&["run", "--output", "jsonl:"]);
    assert!(!ok);
    assert!(stderr.contains("expected jsonl:FILE"), "{stderr}");
}

#[test]
fn pipeline_run_warns_of_an_int8_model_where_the_float_one_is_faster() {
    let int8 = concat!(env!("CARGO_MANIFEST_DIR"), "/models/istnet-edge-int8.onnx");
    let (ok, _, stderr) = common::run(&[
        "run",
        "--model",
        int8,
        "--source",
        "sim:1",
        "--max-frames",
        "1",
        "--output",
        "jsonl:/dev/null",
    ]);
    assert!(ok, "{stderr}");
    assert!(stderr.contains("(edge int8,"), "{stderr}");
    let integer = ["Dotprod", "AvxVnni", "Avx512Vnni", "Avx2"]
        .iter()
        .any(|level| stderr.contains(&format!("kernels at {level}\n")));
    assert_eq!(
        stderr.contains("runs slower than the float one"),
        !integer,
        "{stderr}"
    );
}

/// `boards/NAME.toml` with `(from, to)` replacements, written to `dir`
/// under the same name.
fn altered_board(dir: &std::path::Path, name: &str, changes: &[(&str, &str)]) -> String {
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/boards");
    let mut text =
        std::fs::read_to_string(format!("{shipped}/{name}.toml")).expect("the board file");
    for (from, to) in changes {
        assert!(text.contains(from), "{from}");
        text = text.replacen(from, to, 1);
    }
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).expect("write");
    path.to_str().expect("utf-8").to_string()
}

#[test]
fn pipeline_run_takes_a_board_profile_and_its_flags_override_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/sim_test_8");
    let stream = dir.path().join("stream.bin");
    // The Raspberry Pi 4's profile, its camera a recording and its serial
    // port a file: the profile's model and threads, its source and output.
    let replay = format!("source = \"replay:{fixture}\"");
    let board = altered_board(
        dir.path(),
        "raspberry-pi-4",
        &[
            ("source = \"realsense\"", &replay),
            ("port = \"/dev/istnet-serial\"", "port = \"/dev/null\""),
        ],
    );
    let file_output = format!("file:{}", stream.display());
    let (ok, stdout, stderr) = common::run(&[
        "run",
        "--board",
        &board,
        "--max-frames",
        "2",
        "--output",
        &file_output,
    ]);
    assert!(ok, "{stderr}");
    assert!(stdout.is_empty(), "{stdout}");
    assert!(stderr.contains("istnet-edge.onnx (edge fp32,"), "{stderr}");
    assert!(stderr.contains("2 thread(s)"), "{stderr}");
    // The fixture's first two frames hold 6 and 1 objects.
    let mut decoder = istnet_edge::protocol::Decoder::new();
    let poses = std::fs::read(&stream)
        .expect("the stream")
        .into_iter()
        .filter_map(|b| decoder.push(b))
        .filter(|m| matches!(m, Ok(istnet_edge::protocol::Message::Pose(..))))
        .count();
    assert_eq!(poses, 7);
    // The flags win over the profile: one thread, JSON lines, the first
    // frame only.
    let (ok, stdout, stderr) = common::run(&[
        "run",
        "--board",
        &board,
        "--threads",
        "1",
        "--max-frames",
        "1",
        "--output",
        "jsonl",
    ]);
    assert!(ok, "{stderr}");
    assert!(stderr.contains("1 thread(s)"), "{stderr}");
    assert_eq!(stdout.lines().count(), 6, "{stdout}");
    // A profile whose model is not what it says: refused, naming both.
    let wrong = altered_board(
        dir.path(),
        "raspberry-pi-4",
        &[
            ("source = \"realsense\"", &replay),
            (
                "precision = \"fp32\"",
                "precision = \"int8\"\nrecipe = \"chain\"",
            ),
        ],
    );
    let (ok, _, stderr) = common::run(&["run", "--board", &wrong, "--output", "jsonl"]);
    assert!(!ok);
    assert!(
        stderr.contains("board raspberry-pi-4: model.precision is int8")
            && stderr.contains("istnet-edge.onnx is fp32"),
        "{stderr}"
    );
}

#[test]
fn run_names_the_board_file_and_key_at_fault() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (ok, _, stderr) = common::run(&["run", "--board", "/no/such/board.toml"]);
    assert!(!ok);
    assert!(
        stderr.contains("/no/such/board.toml") && stderr.contains("cannot read"),
        "{stderr}"
    );
    let bad = altered_board(
        dir.path(),
        "raspberry-pi-5",
        &[("threads = 2", "threads = 8")],
    );
    let (ok, _, stderr) = common::run(&["run", "--board", &bad]);
    assert!(!ok);
    assert!(
        stderr.contains("raspberry-pi-5.toml: cpu.threads: 8: expected 1 or 2"),
        "{stderr}"
    );
}

#[test]
fn pipeline_run_prints_a_json_line_per_pose_and_a_summary() {
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/sim_test_8");
    let source = format!("replay:{fixture}");
    let (ok, stdout, stderr) = common::run(&["run", "--source", &source, "--max-frames", "2"]);
    assert!(ok, "{stderr}");
    // The fixture's first two frames hold 6 and 1 objects.
    let lines: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    assert_eq!(lines.len(), 7, "{stdout}");
    for v in &lines {
        for key in [
            "frame",
            "object_id",
            "category",
            "rotation",
            "translation",
            "size",
        ] {
            assert!(!v[key].is_null(), "{key} in {v}");
        }
    }
    assert!(stderr.contains("2 frames in, 2 out"), "{stderr}");
    assert!(stderr.contains("frame in to poses out"), "{stderr}");
    // No --model: the shipped one this CPU runs best, said and loaded.
    let int8 = stderr.contains("the shipped model, int8");
    assert!(
        int8 || stderr.contains("the shipped model, float"),
        "{stderr}"
    );
    let loaded = if int8 { "(edge int8," } else { "(edge fp32," };
    assert!(stderr.contains(loaded), "{stderr}");
    assert!(
        stderr.contains("segmentation by recorded masks"),
        "{stderr}"
    );
    // The same frames segmented from depth: the first frame's six objects
    // found and named again (the second frame's one object stands at the
    // border of a view with too little table).
    let (ok, stdout, stderr) = common::run(&[
        "run",
        "--source",
        &source,
        "--max-frames",
        "1",
        "--segmenter",
        "tabletop",
    ]);
    assert!(ok, "{stderr}");
    assert!(
        stderr.contains("segmentation by tabletop segmenter"),
        "{stderr}"
    );
    let mut categories: Vec<String> = stdout
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("a JSON line");
            v["category"].as_str().expect("category").to_string()
        })
        .collect();
    categories.sort();
    assert_eq!(
        categories,
        ["bottle", "bowl", "camera", "can", "laptop", "mug"],
        "{stdout}"
    );
    let (ok, _, stderr) = common::run(&[
        "run",
        "--source",
        &source,
        "--segmenter",
        "tabletop",
        "--classifier",
        "/nonexistent/classifier.onnx",
    ]);
    assert!(
        !ok && stderr.contains("/nonexistent/classifier.onnx"),
        "{stderr}"
    );
}

#[test]
fn help_explains_each_command() {
    let (ok, stdout, _) = common::run(&["--help"]);
    assert!(ok);
    assert!(stdout.contains("sim") && stdout.contains("inspect") && stdout.contains("eval"));
    let (ok, stdout, _) = common::run(&["sim", "--help"]);
    assert!(ok);
    assert!(stdout.contains("--split") && stdout.contains("--intrinsics"));
    let (ok, stdout, _) = common::run(&["eval", "--help"]);
    assert!(ok);
    assert!(stdout.contains("--results") && stdout.contains("--gt") && stdout.contains("exact"));
}

#[test]
fn replay_poses_streams_every_ground_truth_pose_in_order() {
    use istnet_edge::annotation::Annotation;
    use istnet_edge::frame::Frame;
    use istnet_edge::pose::Pose;
    use istnet_edge::protocol::{flags, Decoder, Message};
    use istnet_edge::recording::Recording;

    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/sim_test_8");
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("stream.bin");
    let output = format!("file:{}", path.to_str().expect("utf-8"));
    let source = format!("replay:{fixture}");
    let (ok, _, stderr) = common::run(&["replay-poses", "--source", &source, "--output", &output]);
    assert!(ok, "{stderr}");
    let bytes = std::fs::read(&path).expect("stream written");
    let mut decoder = Decoder::new();
    let messages: Vec<Message> = bytes
        .iter()
        .filter_map(|&b| decoder.push(b))
        .map(|r| r.expect("no bad frames"))
        .collect();

    // Expected: for each frame its labelled category objects, then the end.
    let mut rec = Recording::open(std::path::Path::new(fixture)).expect("fixture");
    let (mut f, mut a) = (Frame::new(rec.info.intrinsics), Annotation::default());
    let mut it = messages
        .iter()
        .filter(|m| !matches!(m, Message::Status(..)));
    for i in 0..rec.len() {
        rec.read_frame(i, &mut f, &mut a).expect("read");
        let labels: Vec<_> = a
            .instances
            .iter()
            .filter(|l| l.category.is_some())
            .collect();
        for label in &labels {
            let Some(Message::Pose(h, p)) = it.next() else {
                panic!("frame {i}: expected a pose for instance {}", label.id)
            };
            assert_eq!(h.timestamp_us, f.timestamp_us);
            assert_eq!(p.object_id, label.id as u16);
            assert_ne!(p.flags & flags::GROUND_TRUTH, 0);
            assert_eq!(p.flags & flags::SYMMETRIC != 0, label.is_symmetric());
            let got = Pose::from_message(p).expect("category");
            let want = label.pose().expect("pose");
            assert_eq!(got.category, want.category);
            // Stated quantisation: 0.5 µm, 0.05 mm per axis; rotation 0.01°.
            assert!((got.translation - want.translation).norm() < 1e-6);
            assert!((got.size - want.size).norm() < 1e-4);
            assert!(got.rotation.angle_to(&want.rotation).to_degrees() < 0.01);
        }
        let Some(Message::EndOfFrame(_, e)) = it.next() else {
            panic!("frame {i}: expected its end of frame")
        };
        assert_eq!((e.frame_sequence, e.objects as usize), (i, labels.len()));
    }
    assert!(it.next().is_none());
    assert!(messages.iter().any(|m| matches!(m, Message::Status(..))));
}

#[test]
fn pipeline_ctrl_c_ends_a_live_run_with_its_summary() {
    let mut child = common::istnet()
        .args(["run", "--source", "sim:3", "--output", "jsonl"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("istnet run");
    // Running once the first frame's poses are out, however long the
    // model took to load.
    let mut stdout = std::io::BufReader::new(child.stdout.take().expect("stdout"));
    let mut first = String::new();
    std::io::BufRead::read_line(&mut stdout, &mut first).expect("the first poses");
    assert!(first.starts_with('{'), "{first}");
    let drain = std::thread::spawn(move || std::io::copy(&mut stdout, &mut std::io::sink()));
    let pid = i32::try_from(child.id()).expect("a pid");
    // SAFETY: kill only sends a signal to the child started above.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGINT) }, 0);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait") {
            break status;
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("istnet run did not stop on Ctrl-C");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().expect("stderr"), &mut stderr)
        .expect("stderr");
    assert!(status.success(), "{stderr}");
    assert!(drain.join().is_ok_and(|copied| copied.is_ok()));
    assert!(
        stderr.contains("frames in") && stderr.contains("frame in to poses out"),
        "{stderr}"
    );
}

#[test]
fn segment_scores_the_tabletop_regions_against_the_recorded_masks() {
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/sim_test_8");
    let (ok, stdout, stderr) = common::run(&["segment", "--gt", fixture]);
    assert!(ok, "{stderr}");
    // The fixture's 31 objects of a category, every category listed.
    let all = stdout
        .lines()
        .find(|l| l.starts_with("| all |"))
        .unwrap_or_else(|| panic!("no totals in\n{stdout}"));
    let cells: Vec<&str> = all.split('|').map(str::trim).collect();
    assert_eq!(cells[2], "31", "{all}");
    let found: usize = cells[3].parse().expect("found");
    assert!(found >= 25, "{all}");
    for needle in ["| laptop |", "frames: 8", "tabletop regions per frame"] {
        assert!(stdout.contains(needle), "missing {needle:?} in\n{stdout}");
    }
    // With the shipped classifier the regions have classes: a mask AP per
    // category.
    let classifier = concat!(env!("CARGO_MANIFEST_DIR"), "/models/istnet-classifier.onnx");
    let (ok, stdout, stderr) =
        common::run(&["segment", "--gt", fixture, "--classifier", classifier]);
    assert!(ok, "{stderr}");
    let mug = stdout
        .lines()
        .find(|l| l.starts_with("| mug |"))
        .unwrap_or_else(|| panic!("no mug row in\n{stdout}"));
    let ap: f64 = mug
        .split('|')
        .map(str::trim)
        .nth(5)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no mask AP in {mug}"));
    assert!(ap > 50.0, "{mug}");
    // A recording without masks (a camera's) has nothing to score against.
    let dir = tempfile::tempdir().expect("tempdir");
    for entry in std::fs::read_dir(fixture).expect("fixture").flatten() {
        let name = entry.file_name().into_string().expect("utf-8");
        if name == "recording.json" || name.ends_with("_color.png") || name.ends_with("_depth.png")
        {
            std::fs::copy(entry.path(), dir.path().join(&name)).expect("copy");
        }
    }
    let (ok, _, stderr) = common::run(&["segment", "--gt", dir.path().to_str().expect("utf-8")]);
    assert!(!ok && stderr.contains("frame 0 has no masks"), "{stderr}");
}
