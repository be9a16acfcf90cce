//! The per-object input preparation (src/prep.rs) at the edge and paper
//! sizes, on the fixture recording's objects: the whole of it, and the
//! PointNet++ indices alone.
//!
//! `cargo bench --bench prep`; its peer, the numpy reference on the same
//! objects: `training/.venv/bin/python -m training.prep --bench`.

use std::path::Path;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use istnet_edge::annotation::Annotation;
use istnet_edge::frame::Frame;
use istnet_edge::prep::{Prep, PrepConfig};
use istnet_edge::recording::Recording;
use istnet_edge::sim::rng::Rng;

fn bench(c: &mut Criterion) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sim_test_8");
    let mut rec = Recording::open(&dir).expect("fixture");
    let mut frames = Vec::new();
    for i in 0..rec.len() {
        let mut frame = Frame::new(rec.info.intrinsics);
        let mut ann = Annotation::default();
        rec.read_frame(i, &mut frame, &mut ann).expect("frame");
        let ids: Vec<u8> = ann
            .instances
            .iter()
            .filter(|l| l.category.is_some())
            .map(|l| l.id)
            .collect();
        frames.push((frame, ann.mask, ids));
    }
    let objects: Vec<(usize, u8)> = frames
        .iter()
        .enumerate()
        .flat_map(|(f, (_, _, ids))| ids.iter().map(move |&id| (f, id)))
        .collect();
    let mut g = c.benchmark_group("prep_per_object");
    g.throughput(Throughput::Elements(1));
    for (name, config) in [("edge", PrepConfig::edge()), ("paper", PrepConfig::paper())] {
        let mut prep = Prep::new(config);
        let mut rng = Rng::new(1);
        let mut next = 0;
        g.bench_function(name, |b| {
            b.iter(|| {
                let (f, id) = objects[next % objects.len()];
                next += 1;
                let (frame, mask, _) = &frames[f];
                prep.prepare(frame, mask, id, &mut rng).ok()
            })
        });
        g.bench_function(format!("{name}_indices"), |b| {
            b.iter(|| prep.compute_indices())
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
