//! The simulator is a pure function of its seed; train and test splits
//! never share an instance.

use std::collections::HashSet;

use istnet_edge::annotation::Annotation;
use istnet_edge::camera::{Rate, SimSource, Source};
use istnet_edge::frame::Frame;
use istnet_edge::sim::shapes::Split;
use istnet_edge::sim::SimConfig;

fn render(seed: u64, split: Split, n: u64) -> Vec<(Frame, Annotation)> {
    let config = SimConfig {
        split,
        ..SimConfig::default()
    };
    let mut src = SimSource::new(config, seed, Some(n), 30.0, Rate::Unlimited);
    let mut out = Vec::new();
    let (mut f, mut a) = (Frame::new(config.intrinsics), Annotation::default());
    while src.next_frame(&mut f, &mut a).expect("render") {
        out.push((f.clone(), a.clone()));
    }
    out
}

#[test]
fn same_seed_same_frames_other_seed_other_frames() {
    let a = render(11, Split::Train, 2);
    let b = render(11, Split::Train, 2);
    let c = render(12, Split::Train, 2);
    for i in 0..2 {
        assert!(
            a[i].0 == b[i].0 && a[i].1 == b[i].1,
            "frame {i} not reproducible"
        );
        assert!(
            a[i].0.rgb != c[i].0.rgb,
            "frame {i}: seeds 11 and 12 look the same"
        );
    }
    assert!(a[0].0.rgb != a[1].0.rgb, "frames of one recording differ");
}

/// Instance seeds of the category objects, from their model names.
fn instance_seeds(frames: &[(Frame, Annotation)]) -> HashSet<u64> {
    frames
        .iter()
        .flat_map(|(_, a)| a.instances.iter())
        .filter(|l| l.category.is_some())
        .map(|l| {
            let hex = l.model.rsplit('_').next().expect("model name has a seed");
            u64::from_str_radix(hex, 16).expect("hex seed")
        })
        .collect()
}

#[test]
fn train_and_test_instances_never_overlap() {
    let train = instance_seeds(&render(3, Split::Train, 12));
    let test = instance_seeds(&render(3, Split::Test, 12));
    assert!(train.len() > 30 && test.len() > 30);
    assert!(train.is_disjoint(&test));
    assert!(train
        .iter()
        .all(|&s| Split::of_instance_seed(s) == Some(Split::Train)));
    assert!(test
        .iter()
        .all(|&s| Split::of_instance_seed(s) == Some(Split::Test)));
}
