//! Simulator and recording throughput at 640x480 with 3-6 objects.
//!
//! `cargo bench --bench render` reports, per frame: scene layout alone,
//! a whole render (layout, rasterisation, shading, sensor model), the sensor
//! model alone, and writing / reading one recording frame. Frames per
//! second per core = 1 / (time of `render_frame`).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use istnet_edge::annotation::Annotation;
use istnet_edge::frame::Frame;
use istnet_edge::recording::{Provenance, Recording, RecordingWriter};
use istnet_edge::sim::rng::GaussTable;
use istnet_edge::sim::scene::layout;
use istnet_edge::sim::sensor::{SensorInput, SensorModel};
use istnet_edge::sim::shapes::Split;
use istnet_edge::sim::{Rendered, SimConfig, Simulator};

/// Seeds cycled through, so the figure averages over scene variety.
const SEEDS: u64 = 16;

fn bench(c: &mut Criterion) {
    let config = SimConfig::default();
    let mut g = c.benchmark_group("sim_640x480");
    g.throughput(Throughput::Elements(1));

    let mut seed = 0;
    g.bench_function("layout", |b| {
        b.iter(|| {
            seed = (seed + 1) % SEEDS;
            layout(seed, Split::Train)
        })
    });

    let mut sim = Simulator::new(config);
    let mut out = Rendered::new(config.intrinsics);
    g.bench_function("render_frame", |b| {
        b.iter(|| {
            seed = (seed + 1) % SEEDS;
            sim.render_seed(seed, &mut out);
        })
    });

    let k = config.intrinsics;
    let n = k.pixel_count();
    let (cos, lum) = (vec![0.9f32; n], vec![0.5f32; n]);
    let gauss = GaussTable::new();
    let mut shadow = Vec::new();
    let mut depth = vec![0u16; n];
    let sensor = SensorModel::default();
    g.bench_function("sensor_model", |b| {
        b.iter(|| {
            let input = SensorInput {
                width: k.width as usize,
                height: k.height as usize,
                fx: k.fx,
                depth_m: &out.clean_depth_m,
                cos_view: &cos,
                luminance: &lum,
            };
            sensor.measure(&input, 1, &gauss, &mut shadow, &mut depth);
        })
    });

    let dir = tempfile::tempdir().expect("tempdir");
    let provenance = Provenance {
        source: "bench".into(),
        crate_version: env!("CARGO_PKG_VERSION").into(),
        generator_version: None,
        seed: None,
        split: None,
        details: None,
    };
    g.bench_function("write_recording_frame", |b| {
        b.iter_batched(
            || RecordingWriter::create(dir.path(), k, 30.0, provenance.clone()).expect("create"),
            |mut w| w.write(&out.frame, &out.annotation).expect("write"),
            criterion::BatchSize::PerIteration,
        )
    });
    let mut w = RecordingWriter::create(dir.path(), k, 30.0, provenance).expect("create");
    w.write(&out.frame, &out.annotation).expect("write");
    w.finish().expect("finish");
    let mut rec = Recording::open(dir.path()).expect("open");
    let (mut f, mut a) = (Frame::new(k), Annotation::default());
    g.bench_function("read_recording_frame", |b| {
        b.iter(|| rec.read_frame(0, &mut f, &mut a).expect("read"))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
