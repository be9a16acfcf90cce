//! `istnet dataset`'s writer on the fixture recording: one sample per
//! object with a category, shards that match their manifest, the same
//! samples on one thread or two, and truncated or mismatched shards
//! reported with the file and the field.

use std::path::{Path, PathBuf};

use istnet_edge::dataset::{self, read_npy, verify, Augment, DatasetSpec, FrameSource};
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
