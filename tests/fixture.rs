//! The committed recording tests/fixtures/sim_test_8 (made on x86_64 by the
//! command in tests/fixtures/README.md) is reproduced exactly by rendering
//! its seed again. Run on aarch64 under qemu, this is the check that the
//! simulator renders byte-identical frames on both architectures.

use std::path::Path;

use istnet_edge::annotation::Annotation;
use istnet_edge::camera::{Rate, SimSource, Source};
use istnet_edge::frame::Frame;
use istnet_edge::pose::Category;
use istnet_edge::recording::Recording;
use istnet_edge::sim::shapes::Split;
use istnet_edge::sim::{SimConfig, GENERATOR_VERSION};

fn fixture() -> Recording {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sim_test_8");
    Recording::open(&dir).expect("fixture recording opens")
}

#[test]
fn fixture_covers_all_six_categories() {
    let mut rec = fixture();
    assert!(rec.len() >= 8);
    let mut seen = [0u32; 6];
    let mut f = Frame::new(rec.info.intrinsics);
    let mut a = Annotation::default();
    for i in 0..rec.len() {
        rec.read_frame(i, &mut f, &mut a).expect("read");
        for inst in &a.instances {
            if let Some(c) = inst.category {
                seen[c.index()] += 1;
            }
        }
    }
    for c in Category::ALL {
        assert!(seen[c.index()] > 0, "no {} in the fixture", c.name());
    }
}

#[test]
fn rendering_the_fixture_seed_reproduces_it_exactly() {
    let mut rec = fixture();
    let p = rec.info.provenance.clone();
    assert_eq!(
        p.generator_version,
        Some(GENERATOR_VERSION),
        "the generator changed: regenerate the fixture (tests/fixtures/README.md)"
    );
    assert_eq!(
        p.details.as_deref(),
        Some("intrinsics=real275 ir_shadow=false")
    );
    let split = p
        .split
        .as_deref()
        .and_then(Split::from_name)
        .expect("split");
    let seed = p.seed.expect("seed");
    let config = SimConfig {
        intrinsics: rec.info.intrinsics,
        split,
        ..SimConfig::default()
    };
    let mut src = SimSource::new(
        config,
        seed,
        Some(rec.len() as u64),
        rec.info.frame_rate,
        Rate::Unlimited,
    );
    let (mut f, mut a) = (Frame::new(rec.info.intrinsics), Annotation::default());
    let (mut rf, mut ra) = (Frame::new(rec.info.intrinsics), Annotation::default());
    for i in 0..rec.len() {
        assert!(src.next_frame(&mut f, &mut a).expect("render"));
        rec.read_frame(i, &mut rf, &mut ra).expect("read");
        let diff = |x: &[u8], y: &[u8]| x.iter().zip(y).filter(|(p, q)| p != q).count();
        assert!(
            f.rgb == rf.rgb,
            "frame {i}: {} colour bytes differ",
            diff(&f.rgb, &rf.rgb)
        );
        assert!(f.depth_mm == rf.depth_mm, "frame {i}: depth differs");
        assert!(a.mask == ra.mask, "frame {i}: mask differs");
        assert!(
            a.coord == ra.coord,
            "frame {i}: {} coord bytes differ",
            diff(&a.coord, &ra.coord)
        );
        assert_eq!(a.instances, ra.instances, "frame {i}: labels differ");
        assert_eq!((f.sequence, f.timestamp_us), (rf.sequence, rf.timestamp_us));
    }
}
