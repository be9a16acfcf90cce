//! Per-frame cost of turning device buffers into a `Frame`, at 640x480 and
//! 1280x720: each colour format to RGB8, depth in 1 mm units (copied) and
//! 0.1 mm units (D405, scaled), and a whole frame (YUYV + Z16); beside a
//! plain copy of the same bytes as the peer to compare against.
//! `cargo bench --bench convert`.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use istnet_edge::camera::convert::{
    color_to_rgb, depth_to_mm, fill_frame, ColorBuffer, ColorFormat, DepthBuffer,
};
use istnet_edge::frame::{Frame, Intrinsics};

fn bench(c: &mut Criterion) {
    for (w, h) in [(640u32, 480u32), (1280, 720)] {
        let n = (w * h) as usize;
        let size = format!("{w}x{h}");
        let bytes: Vec<u8> = (0..4 * n).map(|i| (i * 31 % 251) as u8).collect();
        let z16: Vec<u8> = (0..n)
            .flat_map(|i| ((i % 9000) as u16).to_le_bytes())
            .collect();
        let mut rgb = vec![0u8; 3 * n];
        let mut depth = vec![0u16; n];
        let mut g = c.benchmark_group("convert");
        g.throughput(Throughput::Elements(n as u64));
        g.bench_function(BenchmarkId::new("memcpy_rgb8_peer", &size), |b| {
            b.iter(|| rgb.copy_from_slice(&bytes[..3 * n]))
        });
        for (name, format, bpp) in [
            ("rgb8", ColorFormat::Rgb8, 3),
            ("bgr8", ColorFormat::Bgr8, 3),
            ("bgra8", ColorFormat::Bgra8, 4),
            ("yuyv", ColorFormat::Yuyv, 2),
            ("nv12", ColorFormat::Nv12, 1),
        ] {
            let buf = ColorBuffer {
                data: &bytes,
                width: w,
                height: h,
                stride: bpp * w as usize,
                format,
            };
            g.bench_function(BenchmarkId::new(name, &size), |b| {
                b.iter(|| color_to_rgb(&buf, &mut rgb).expect("converts"))
            });
        }
        for (name, unit) in [("depth_1mm", 0.001f32), ("depth_0.1mm", 0.0001)] {
            let buf = DepthBuffer {
                data: &z16,
                width: w,
                height: h,
                stride: 2 * w as usize,
                metres_per_unit: unit,
            };
            g.bench_function(BenchmarkId::new(name, &size), |b| {
                b.iter(|| depth_to_mm(&buf, &mut depth).expect("converts"))
            });
        }
        let k = Intrinsics {
            width: w,
            height: h,
            fx: 600.0,
            fy: 600.0,
            cx: w as f64 / 2.0,
            cy: h as f64 / 2.0,
        };
        let mut frame = Frame::new(k);
        let color = ColorBuffer {
            data: &bytes,
            width: w,
            height: h,
            stride: 2 * w as usize,
            format: ColorFormat::Yuyv,
        };
        let depth_buf = DepthBuffer {
            data: &z16,
            width: w,
            height: h,
            stride: 2 * w as usize,
            metres_per_unit: 0.001,
        };
        g.bench_function(BenchmarkId::new("frame_yuyv_z16", &size), |b| {
            b.iter(|| fill_frame(&mut frame, k, &color, &depth_buf).expect("fills"))
        });
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
