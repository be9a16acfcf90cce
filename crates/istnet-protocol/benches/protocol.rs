//! Serial codec cost per message: encoding a pose (quantisation, CRC, COBS)
//! and decoding its frame byte by byte, plus the raw CRC and COBS steps.
//! `cargo bench --bench protocol`.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use istnet_protocol::{
    cobs_encode, crc16_ibm3740, encode, matrix_from_quaternion, Decoder, Header, Message,
    Placement, PoseMessage, MAX_FRAME,
};

fn bench(c: &mut Criterion) {
    let q = [0.8f64, -0.4, 0.2, 0.4];
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let placement = Placement {
        rotation: matrix_from_quaternion(q.map(|v| v / n)),
        translation_m: [0.12, -0.03, 0.74],
        size_m: [0.11, 0.09, 0.08],
    };
    let header = Header {
        sequence: 17,
        timestamp_us: 123_456_789,
    };
    let mut g = c.benchmark_group("protocol");
    g.throughput(Throughput::Elements(1));
    let mut out = [0u8; MAX_FRAME];
    g.bench_function("encode_pose", |b| {
        b.iter(|| {
            let msg = Message::Pose(header, PoseMessage::quantise(3, 5, 0, &placement, 0.8));
            encode(&msg, &mut out).expect("fits")
        })
    });
    let msg = Message::Pose(header, PoseMessage::quantise(3, 5, 0, &placement, 0.8));
    let n = encode(&msg, &mut out).expect("fits");
    let frame = out[..n].to_vec();
    let mut decoder = Decoder::new();
    g.bench_function("decode_pose", |b| {
        b.iter(|| {
            let mut last = None;
            for &byte in &frame {
                if let Some(r) = decoder.push(byte) {
                    last = Some(r);
                }
            }
            last
        })
    });
    let packet = [0x5Au8; 46];
    g.bench_function("crc16_46_bytes", |b| b.iter(|| crc16_ibm3740(&packet)));
    g.bench_function("cobs_46_bytes", |b| {
        b.iter(|| cobs_encode(&packet, &mut out))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
