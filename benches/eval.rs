//! Time to evaluate a REAL275-sized result set: 2750 images, 6 ground-truth
//! objects and 6 predictions each, on the full published grids (101 IoU
//! thresholds, 62 × 22 pose thresholds), one thread, for each IoU mode.
//! `cargo bench --bench eval`.

use criterion::{criterion_group, criterion_main, Criterion};
use istnet_edge::eval::{evaluate, BoxPose, Grids, GroundTruth, Image, IouMode, Prediction};
use istnet_edge::math::{Mat3, Vec3};
use istnet_edge::pose::Category;
use istnet_edge::sim::rng::Rng;

/// Images like a REAL275 test run: each object seen, predicted with a few
/// degrees and centimetres of error and some size error.
fn result_set(images: usize) -> Vec<Image> {
    let mut rng = Rng::new(5);
    (0..images)
        .map(|i| {
            let mut image = Image {
                id: i.to_string(),
                ..Image::default()
            };
            for k in 0..6 {
                let category = Category::ALL[(i + k) % 6];
                let rotation = Mat3::rot_y(rng.range(0.0, 6.3)) * Mat3::rot_x(rng.range(-0.8, 0.8));
                let t = Vec3::new(
                    rng.range(-0.3, 0.3),
                    rng.range(-0.2, 0.2),
                    rng.range(0.5, 1.3),
                );
                let size = Vec3::new(
                    rng.range(0.06, 0.3),
                    rng.range(0.06, 0.25),
                    rng.range(0.06, 0.3),
                );
                let handle_visible = rng.unit() < 0.6;
                image.ground_truth.push(GroundTruth {
                    category,
                    placement: BoxPose {
                        linear: rotation,
                        translation: t,
                        extent: size,
                    },
                    symmetric: category.is_symmetric(handle_visible),
                });
                let error =
                    Mat3::rot_x(rng.range(-0.15, 0.15)) * Mat3::rot_z(rng.range(-0.15, 0.15));
                let shift = Vec3::new(
                    rng.range(-0.03, 0.03),
                    rng.range(-0.03, 0.03),
                    rng.range(-0.03, 0.03),
                );
                image.predictions.push(Prediction {
                    category,
                    score: rng.unit(),
                    placement: Some(BoxPose {
                        linear: error * rotation,
                        translation: t + shift,
                        extent: size * rng.range(0.8, 1.2),
                    }),
                });
            }
            image
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let images = result_set(2750);
    let grids = Grids::published();
    let mut g = c.benchmark_group("eval_2750_images");
    g.sample_size(10);
    for mode in IouMode::ALL {
        g.bench_function(mode.name(), |b| b.iter(|| evaluate(&images, mode, &grids)));
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
