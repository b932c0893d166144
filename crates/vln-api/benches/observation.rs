//! Encoding and decoding one by-value observation (36 x 2048 floats, five candidates): the
//! hand-written `Observation` (one block copy of the packed features) against prost's derive
//! of the same message (one float at a time).
//!
//! `cargo bench -p vln-api --bench observation -- --warm-up-time 1 --measurement-time 3`

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use prost::Message;
use vln_api::{Candidate, Observation};

#[path = "../tests/support/derived.rs"]
mod derived;
use derived::Derived;

fn observation() -> Observation {
    Observation {
        features: (0..36 * 2048).map(|i| (i as f32 * 0.01).sin()).collect(),
        heading: 0.7,
        elevation: 0.0,
        candidates: (0..5)
            .map(|i| Candidate {
                view_index: 12 + i,
                heading: i as f32 * 0.5,
                elevation: 0.0,
                viewpoint_id: format!("viewpoint-{i}"),
            })
            .collect(),
        viewpoint: None,
    }
}

fn codec(c: &mut Criterion) {
    let ours = observation();
    let theirs = Derived::from(&ours);
    let wire = ours.encode_to_vec();
    assert_eq!(wire, theirs.encode_to_vec());
    let mut g = c.benchmark_group("observation");
    g.throughput(Throughput::Bytes(wire.len() as u64));
    g.bench_function("encode/hand-written", |b| {
        b.iter(|| black_box(&ours).encode_to_vec())
    });
    g.bench_function("encode/prost-derive", |b| {
        b.iter(|| black_box(&theirs).encode_to_vec())
    });
    g.bench_function("decode/hand-written", |b| {
        b.iter(|| Observation::decode(black_box(wire.as_slice())).map(|o| o.features.len()))
    });
    g.bench_function("decode/prost-derive", |b| {
        b.iter(|| Derived::decode(black_box(wire.as_slice())).map(|o| o.features.len()))
    });
    g.finish();
}

criterion_group!(benches, codec);
criterion_main!(benches);
