//! `istnet dataset`'s writer on the fixture recording: one sample per
//! object with a category, shards that match their manifest, the same
//! samples on one thread or two, and truncated or mismatched shards
//! reported with the file and the field.

use std::path::{Path, PathBuf};

use istnet_edge::dataset::{
    self, read_npy, verify, Augment, DatasetKind, DatasetSpec, FrameSource,
};
use istnet_edge::prep::PrepConfig;
use istnet_edge::recording::Recording;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sim_test_8")
}

fn write(out: &Path, threads: usize, augment: Option<Augment>) -> dataset::Manifest {
    let spec = DatasetSpec {
        source: FrameSource::Recording(fixture()),
        frames: u64::MAX,
        prep: PrepConfig::edge(),
        config_name: "edge".into(),
        kind: DatasetKind::Poses,
        augment,
        out: out.to_path_buf(),
        shard_frames: 3,
        threads,
    };
    dataset::write_dataset(&spec, &|_| {}).expect("dataset written")
}

#[test]
fn one_sample_per_categorised_object_and_the_same_on_two_threads() {
    let dir = tempfile::tempdir().expect("tempdir");
    let one = write(&dir.path().join("one"), 1, Some(Augment::TRAINING));
    let two = write(&dir.path().join("two"), 2, Some(Augment::TRAINING));
    let rec = Recording::open(&fixture()).expect("fixture");
    let mut objects = 0;
    for i in 0..rec.len() {
        let label = rec.read_label(i).expect("label").expect("labelled");
        objects += label
            .instances
            .iter()
            .filter(|l| l.category.is_some())
            .count();
    }
    assert_eq!(
        one.samples + one.skipped.too_few_pixels + one.skipped.empty_mask,
        objects
    );
    assert!(one.samples > 20, "{} samples", one.samples);
    assert_eq!(one.shards.len(), 3);
    verify(&dir.path().join("one")).expect("shards match the manifest");
    for field in &one.fields {
        for shard in &one.shards {
            let a = read_npy(
                &dir.path()
                    .join("one")
                    .join(&shard.dir)
                    .join(format!("{}.npy", field.name)),
            );
            let b = read_npy(
                &dir.path()
                    .join("two")
                    .join(&shard.dir)
                    .join(format!("{}.npy", field.name)),
            );
            assert_eq!(
                a.expect("one").2,
                b.expect("two").2,
                "{} of {}",
                field.name,
                shard.dir
            );
        }
    }
    assert_eq!(one.samples, two.samples);
}

#[test]
fn truncated_or_mismatched_shards_are_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("ds");
    let manifest = write(&out, 1, None);
    let shard = out.join(&manifest.shards[1].dir);
    let file = shard.join("qo.npy");
    let bytes = std::fs::read(&file).expect("qo");
    std::fs::write(&file, &bytes[..bytes.len() - 7]).expect("truncate");
    let msg = verify(&out).expect_err("truncated").to_string();
    assert!(
        msg.contains("shard-00001") && msg.contains("qo.npy"),
        "{msg}"
    );
    std::fs::write(&file, &bytes).expect("restore");
    verify(&out).expect("restored");
    // A field of another shape than the manifest says.
    let points = shard.join("points.npy");
    std::fs::copy(shard.join("qo.npy"), &points).expect("copy");
    std::fs::copy(shard.join("rotation.npy"), &points).expect("copy");
    let msg = verify(&out).expect_err("mismatched").to_string();
    assert!(
        msg.contains("points.npy") && msg.contains("field points"),
        "{msg}"
    );
}

/// Decodes a PNG of the fixture: its samples and its channel count.
fn png_samples(path: &Path) -> (Vec<u8>, usize) {
    let decoder = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(path).expect("open"),
    ));
    let mut reader = decoder.read_info().expect("png");
    let mut buf = vec![0; reader.output_buffer_size().expect("size")];
    let info = reader.next_frame(&mut buf).expect("decode");
    (buf, info.color_type.samples())
}

fn write_rgb(path: &Path, rgb: &[u8]) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).expect("create"));
    let mut enc = png::Encoder::new(file, 640, 480);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().expect("header");
    w.write_image_data(rgb).expect("data");
}

/// Eight simulated test frames with CAMERA25's camera, recorded in `dir`.
fn camera25_recording(dir: &Path) -> PathBuf {
    use istnet_edge::annotation::Annotation;
    use istnet_edge::camera::{Rate, SimSource, Source};
    use istnet_edge::frame::{Frame, Intrinsics};
    use istnet_edge::recording::{Provenance, RecordingWriter};
    use istnet_edge::sim::{shapes::Split, SimConfig};
    let config = SimConfig {
        intrinsics: Intrinsics::CAMERA25,
        split: Split::Test,
        ..SimConfig::default()
    };
    let provenance = Provenance {
        source: "sim".into(),
        crate_version: "test".into(),
        generator_version: None,
        seed: Some(25),
        split: Some("test".into()),
        details: None,
    };
    let mut src = SimSource::new(config, 25, Some(8), 30.0, Rate::Unlimited);
    let mut w =
        RecordingWriter::create(dir, Intrinsics::CAMERA25, 30.0, provenance).expect("create");
    let (mut frame, mut ann) = (Frame::new(Intrinsics::CAMERA25), Annotation::default());
    while src.next_frame(&mut frame, &mut ann).expect("render") {
        w.write(&frame, &ann).expect("write");
    }
    w.finish().expect("finish");
    dir.to_path_buf()
}

/// The recording `source` laid out as the NOCS release has REAL275
/// (`Real/test/scene_1`, 16-bit depth, `obj_models/real_test/MODEL.txt`)
/// or CAMERA25 (`CAMERA/val/00000`, four-column meta, the composed depth
/// RGB-encoded under `camera_full_depths`, an object-only depth of zeros,
/// `obj_models/val/SYNSET/MODEL/bbox.txt`), without its labels. Returns
/// the subset folder.
fn nocs_tree(source: &Path, root: &Path, camera: bool) -> PathBuf {
    let rec = Recording::open(source).expect("source recording");
    let (subset, scene) = if camera {
        (root.join("CAMERA/val"), root.join("CAMERA/val/00000"))
    } else {
        (root.join("Real/test"), root.join("Real/test/scene_1"))
    };
    std::fs::create_dir_all(&scene).expect("scene");
    let composed = root.join("camera_full_depths/val/00000");
    std::fs::create_dir_all(&composed).expect("composed");
    for i in 0..rec.len() {
        let src = |kind: &str| source.join(format!("{i:04}_{kind}"));
        let dst = |kind: &str| scene.join(format!("{i:04}_{kind}"));
        for kind in ["color.png", "mask.png", "coord.png"] {
            std::fs::copy(src(kind), dst(kind)).expect("copy");
        }
        let label = rec.read_label(i).expect("label").expect("labelled");
        let mut meta = String::new();
        for l in &label.instances {
            let unit: Vec<f64> = l.size.iter().map(|s| s / l.scale).collect();
            let model = &l.model;
            if camera {
                let synset = l.category.map_or("distractor", |c| c.name());
                meta += &format!("{} {} {synset} {model}\n", l.id, l.class_id());
                let dir = root.join("obj_models/val").join(synset).join(model);
                std::fs::create_dir_all(&dir).expect("models");
                let corner = |sign: f64| {
                    unit.iter()
                        .map(|e| format!("{}", sign * e / 2.0))
                        .collect::<Vec<_>>()
                        .join(" ")
                };
                let text = format!("{}\n{}\n", corner(1.0), corner(-1.0));
                std::fs::write(dir.join("bbox.txt"), text).expect("bbox");
            } else {
                meta += &format!("{} {} {model}\n", l.id, l.class_id());
                let dir = root.join("obj_models/real_test");
                std::fs::create_dir_all(&dir).expect("models");
                let text = format!("{} {} {}\n", l.size[0], l.size[1], l.size[2]);
                std::fs::write(dir.join(format!("{model}.txt")), text).expect("size");
            }
        }
        std::fs::write(dst("meta.txt"), meta).expect("meta");
        if camera {
            let (depth, _) = png_samples(&src("depth.png"));
            let mut encoded = Vec::with_capacity(depth.len() / 2 * 3);
            for b in depth.chunks_exact(2) {
                let mm = match u16::from_be_bytes([b[0], b[1]]) {
                    0 => 32001,
                    v => v,
                };
                encoded.extend_from_slice(&[(mm & 0xFF) as u8, (mm >> 8) as u8, 0]);
            }
            write_rgb(&composed.join(format!("{i:04}_composed.png")), &encoded);
            write_rgb(&dst("depth.png"), &vec![0; encoded.len()]);
        } else {
            std::fs::copy(src("depth.png"), dst("depth.png")).expect("copy");
        }
    }
    subset
}

#[test]
fn nocs_folders_give_the_poses_their_nocs_maps_and_depth_imply() {
    use istnet_edge::annotation::Annotation;
    use istnet_edge::frame::Frame;
    use istnet_edge::math::{Mat3, Vec3};
    use istnet_edge::recording::{NocsDataset, NocsRelease, MIN_ALIGN_PIXELS};
    let dir = tempfile::tempdir().expect("tempdir");
    let camera25 = camera25_recording(&dir.path().join("camera25"));
    for (camera, release) in [(false, NocsRelease::Real275), (true, NocsRelease::Camera25)] {
        let source = if camera { camera25.clone() } else { fixture() };
        let rec = Recording::open(&source).expect("source");
        let root = dir.path().join(release.name());
        let subset = nocs_tree(&source, &root, camera);
        assert!(NocsDataset::is_layout(&subset) && !NocsDataset::is_layout(&fixture()));
        let mut set = NocsDataset::open(&subset, None).expect("open");
        assert_eq!(
            (set.release(), set.len(), set.incomplete()),
            (release, 8, 0)
        );
        let (mut frame, mut ann) = (Frame::new(release.intrinsics()), Annotation::default());
        let mut worst = [0.0f64; 3];
        for i in 0..rec.len() {
            let skips = set
                .read_frame(i as usize, &mut frame, &mut ann)
                .expect("frame");
            let truth = rec.read_label(i).expect("label").expect("labelled");
            let mut expected = 0;
            let mut distractors = 0;
            for t in &truth.instances {
                let with_depth = ann
                    .mask
                    .iter()
                    .zip(&frame.depth_mm)
                    .filter(|&(&id, &d)| id == t.id && d > 0)
                    .count();
                if t.category.is_none() {
                    distractors += 1;
                    continue;
                }
                // Too few depth pixels, or a mask as wide as the image (the
                // NOCS tools' rendering-error rule): no pose.
                let [x0, y0, x1, y1] = t.bbox;
                if with_depth < MIN_ALIGN_PIXELS || x1 - x0 >= 600 || y1 - y0 >= 440 {
                    continue;
                }
                expected += 1;
                let got = ann
                    .instances
                    .iter()
                    .find(|l| l.id == t.id)
                    .unwrap_or_else(|| {
                        panic!("{release:?} frame {i}: instance {} unaligned", t.id)
                    });
                assert_eq!(
                    (got.category, &got.model, got.bbox),
                    (t.category, &t.model, t.bbox)
                );
                assert_eq!(got.visible_pixels, t.visible_pixels);
                let angle = Mat3::from_rows(got.rotation)
                    .angle_to(&Mat3::from_rows(t.rotation))
                    .to_degrees();
                let shift = (Vec3::from_array(got.translation) - Vec3::from_array(t.translation))
                    .norm()
                    * 1e3;
                let size = (0..3)
                    .map(|k| (got.size[k] / t.size[k] - 1.0).abs())
                    .fold(0.0, f64::max);
                worst = [worst[0].max(angle), worst[1].max(shift), worst[2].max(size)];
            }
            assert_eq!(ann.instances.len(), expected, "{release:?} frame {i}");
            assert_eq!(skips.distractors, distractors, "{release:?} frame {i}");
        }
        eprintln!(
            "{release:?}: worst rotation {:.3} deg, translation {:.2} mm, size {:.4}",
            worst[0], worst[1], worst[2]
        );
        assert!(
            worst[0] < 3.0 && worst[1] < 4.0 && worst[2] < 0.03,
            "{release:?}: {worst:?}"
        );
    }
}

#[test]
fn nocs_folders_make_datasets_and_name_what_is_missing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let camera25 = camera25_recording(&dir.path().join("camera25"));
    let subset = nocs_tree(&camera25, &dir.path().join("nocs"), true);
    let spec = |out: &str| DatasetSpec {
        source: FrameSource::from_dir(&subset, None),
        frames: u64::MAX,
        prep: PrepConfig::edge(),
        config_name: "edge".into(),
        kind: DatasetKind::Poses,
        augment: None,
        out: dir.path().join(out),
        shard_frames: 4,
        threads: 2,
    };
    let manifest = dataset::write_dataset(&spec("ds"), &|_| {}).expect("dataset");
    assert!(
        manifest.source.starts_with("CAMERA25 val"),
        "{}",
        manifest.source
    );
    assert_eq!(manifest.split, "val");
    assert!(manifest.samples > 20, "{} samples", manifest.samples);
    verify(&dir.path().join("ds")).expect("shards match the manifest");
    // The same objects as the recording with its labels gives.
    let labelled = dataset::write_dataset(
        &DatasetSpec {
            source: FrameSource::Recording(camera25),
            ..spec("labelled")
        },
        &|_| {},
    )
    .expect("labelled");
    assert_eq!(
        manifest.samples + manifest.skipped.no_pose,
        labelled.samples + labelled.skipped.too_few_pixels
    );
    // A frame without its composed depth is left out and counted.
    std::fs::remove_file(
        dir.path()
            .join("nocs/camera_full_depths/val/00000/0003_composed.png"),
    )
    .expect("remove");
    let set = istnet_edge::recording::NocsDataset::open(&subset, None).expect("open");
    assert_eq!((set.len(), set.incomplete()), (7, 1));
    assert!(set.describe().contains("1 left out"), "{}", set.describe());
    // A model's box file missing is an error naming it.
    let mugs = dir.path().join("nocs/obj_models/val/mug");
    let model = std::fs::read_dir(&mugs)
        .expect("mug models")
        .flatten()
        .next()
        .expect("a mug")
        .file_name()
        .into_string()
        .expect("name");
    let bbox = mugs.join(&model).join("bbox.txt");
    std::fs::remove_file(&bbox).expect("remove");
    let msg = dataset::write_dataset(&spec("ds2"), &|_| {})
        .expect_err("missing model")
        .to_string();
    assert!(msg.contains(&format!("{model}/bbox.txt")), "{msg}");
    std::fs::write(&bbox, "0.1 0.2\n").expect("write");
    let msg = dataset::write_dataset(&spec("ds3"), &|_| {})
        .expect_err("bad model")
        .to_string();
    assert!(
        msg.contains("bbox.txt") && msg.contains("2 numbers"),
        "{msg}"
    );
    // Without obj_models the folder is refused, saying what it needs.
    std::fs::remove_dir_all(dir.path().join("nocs/obj_models")).expect("remove");
    let msg = istnet_edge::recording::NocsDataset::open(&subset, None)
        .err()
        .expect("no models")
        .to_string();
    assert!(
        msg.contains("obj_models") && msg.contains("--nocs-models"),
        "{msg}"
    );
}
