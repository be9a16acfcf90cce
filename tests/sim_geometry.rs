//! The simulator's ground truth agrees with its pixels: every object pixel,
//! back-projected with its exact depth and taken into the canonical frame by
//! the inverse ground-truth pose, lies inside the object's canonical box and
//! matches the NOCS coord map.

use istnet_edge::annotation::{decode_nocs, BACKGROUND};
use istnet_edge::sim::shapes::Split;
use istnet_edge::sim::{Rendered, SimConfig, Simulator};

fn check_seed(split: Split, seed: u64) -> usize {
    let config = SimConfig {
        split,
        ..SimConfig::default()
    };
    let mut sim = Simulator::new(config);
    let mut out = Rendered::new(config.intrinsics);
    sim.render_seed(seed, &mut out);
    let k = out.frame.intrinsics;
    let ann = &out.annotation;
    let mut checked = 0;
    for inst in &ann.instances {
        let Some(pose) = inst.pose() else { continue };
        let half = pose.size * (0.5 / inst.scale);
        for (i, &m) in ann.mask.iter().enumerate() {
            if m != inst.id {
                continue;
            }
            let (u, v) = ((i % k.width as usize) as f64, (i / k.width as usize) as f64);
            let z = out.clean_depth_m[i] as f64;
            assert!(
                z.is_finite() && z > 0.0,
                "seed {seed}: pixel {i} has no depth"
            );
            let p = k.back_project(u, v, z);
            let nocs = pose.to_canonical(p) * (1.0 / inst.scale);
            // f32 depth: 1e-7 relative, well under 1e-4 of the diagonal.
            let tol = 1e-4;
            assert!(
                nocs.x.abs() <= half.x + tol
                    && nocs.y.abs() <= half.y + tol
                    && nocs.z.abs() <= half.z + tol,
                "seed {seed} {:?} pixel ({u},{v}): {nocs:?} outside box {half:?}",
                inst.category
            );
            let coord = decode_nocs([ann.coord[3 * i], ann.coord[3 * i + 1], ann.coord[3 * i + 2]]);
            let err = (coord - nocs).norm();
            assert!(
                err <= 0.02,
                "seed {seed} {:?} pixel ({u},{v}): coord map {coord:?} vs back-projection {nocs:?}",
                inst.category
            );
            checked += 1;
        }
    }
    // Background and distractor pixels carry no NOCS coordinates.
    for (i, &m) in ann.mask.iter().enumerate() {
        let is_category = ann
            .instances
            .iter()
            .any(|l| l.id == m && l.category.is_some());
        if m == BACKGROUND || !is_category {
            assert_eq!(&ann.coord[3 * i..3 * i + 3], &[0, 0, 0]);
        }
    }
    checked
}

#[test]
fn object_pixels_back_project_into_their_box_and_match_the_coord_map() {
    let mut total = 0;
    for seed in 0..4 {
        total += check_seed(Split::Train, seed);
        total += check_seed(Split::Test, seed);
    }
    assert!(total > 50_000, "only {total} object pixels checked");
}

#[test]
fn labels_are_consistent_with_the_mask() {
    let mut sim = Simulator::new(SimConfig::default());
    let mut out = Rendered::new(sim.config.intrinsics);
    for seed in 10..14 {
        sim.render_seed(seed, &mut out);
        let w = out.frame.width() as usize;
        for inst in &out.annotation.instances {
            let [x0, y0, x1, y1] = inst.bbox;
            let mut seen = (u32::MAX, u32::MAX, 0, 0);
            for (i, _) in out
                .annotation
                .mask
                .iter()
                .enumerate()
                .filter(|(_, &m)| m == inst.id)
            {
                let (x, y) = ((i % w) as u32, (i / w) as u32);
                seen = (seen.0.min(x), seen.1.min(y), seen.2.max(x), seen.3.max(y));
            }
            assert_eq!((x0, y0, x1, y1), seen, "seed {seed} instance {}", inst.id);
            assert!((inst.pose().map_or(inst.scale, |p| p.scale()) - inst.scale).abs() < 1e-12);
            assert_eq!(
                inst.handle_visible.is_some(),
                inst.category == Some(istnet_edge::pose::Category::Mug)
            );
        }
    }
}
