//! The hand-written `Observation` against prost's derive of the same message (an independent
//! implementation of the proto's wire format): the same bytes out, the same fields back, the
//! same errors on malformed input, whatever the buffer's chunking.

use prost::bytes::{Buf, Bytes};
use prost::Message;
use vln_api::{Candidate, Observation, StepRequest, ViewpointRef};

#[path = "support/derived.rs"]
mod derived;
use derived::Derived;

/// The same message with its floats unpacked (one key per float), as an old encoder may send.
#[derive(Clone, PartialEq, prost::Message)]
struct Unpacked {
    #[prost(float, repeated, packed = "false", tag = "1")]
    features: Vec<f32>,
    #[prost(float, tag = "2")]
    heading: f32,
}

fn derived(o: &Observation) -> Derived {
    Derived::from(o)
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn same(a: &Observation, b: &Derived) {
    assert_eq!(bits(&a.features), bits(&b.features));
    assert_eq!(a.heading.to_bits(), b.heading.to_bits());
    assert_eq!(a.elevation.to_bits(), b.elevation.to_bits());
    assert_eq!(a.candidates, b.candidates);
    assert_eq!(a.viewpoint, b.viewpoint);
}

fn samples() -> Vec<Observation> {
    let candidate = |i: u32| Candidate {
        view_index: i,
        heading: 0.25 * i as f32 - 1.0,
        elevation: -0.5,
        viewpoint_id: format!("vp{i}"),
    };
    let panorama: Vec<f32> = (0..36 * 64)
        .map(|i| (i as f32 * 0.37).sin() * 3.0)
        .collect();
    vec![
        Observation::default(),
        Observation {
            features: panorama.clone(),
            heading: 1.25,
            elevation: -0.5,
            candidates: (0..5).map(candidate).collect(),
            viewpoint: None,
        },
        Observation {
            // Non-finite and signed-zero floats keep their bits; -0.0 headings are left out.
            features: vec![f32::NAN, -0.0, f32::INFINITY, f32::MIN_POSITIVE, 1e-45],
            heading: -0.0,
            elevation: f32::NAN,
            candidates: vec![],
            viewpoint: None,
        },
        Observation {
            features: vec![],
            heading: 0.1,
            elevation: 0.0,
            candidates: vec![candidate(7)],
            viewpoint: Some(ViewpointRef {
                scan: "2azQ1b91cZZ".into(),
                viewpoint_id: "60f5f4".into(),
            }),
        },
        Observation {
            // Longer than a one-byte length prefix, and than 16 KiB HTTP/2 frames.
            features: (0..36 * 2048).map(|i| i as f32 / 7.0).collect(),
            ..Observation::default()
        },
    ]
}

#[test]
fn encodes_the_bytes_prost_derives() {
    for o in samples() {
        let d = derived(&o);
        assert_eq!(o.encoded_len(), d.encoded_len());
        assert_eq!(o.encode_to_vec(), d.encode_to_vec());
    }
}

#[test]
fn decodes_what_prost_derives_encodes() {
    for o in samples() {
        let wire = derived(&o).encode_to_vec();
        let back = Observation::decode(wire.as_slice()).unwrap();
        same(&back, &Derived::decode(wire.as_slice()).unwrap());
        // Every float comes back with its bits (a -0.0 angle is left out, as a default).
        assert_eq!(bits(&back.features), bits(&o.features));
    }
}

#[test]
fn decodes_unpacked_floats_and_repeated_blocks() {
    let u = Unpacked {
        features: vec![1.5, -2.0, 3.25],
        heading: 0.5,
    };
    let wire = u.encode_to_vec();
    let o = Observation::decode(wire.as_slice()).unwrap();
    assert_eq!(o.features, u.features);
    assert_eq!(o.heading, 0.5);
    // Two packed blocks of the same field append, as protobuf merges them.
    let (a, b) = (
        Observation {
            features: vec![1.0, 2.0],
            ..Default::default()
        },
        Observation {
            features: vec![3.0],
            ..Default::default()
        },
    );
    let mut wire = a.encode_to_vec();
    wire.extend(b.encode_to_vec());
    assert_eq!(
        Observation::decode(wire.as_slice()).unwrap().features,
        vec![1.0, 2.0, 3.0]
    );
    assert_eq!(
        Derived::decode(wire.as_slice()).unwrap().features,
        vec![1.0, 2.0, 3.0]
    );
}

/// A buffer of two chunks, split at `at`: the fast path's length prefix or block may straddle.
fn split(wire: &[u8], at: usize) -> impl Buf {
    let (a, b) = wire.split_at(at);
    Bytes::copy_from_slice(a).chain(Bytes::copy_from_slice(b))
}

#[test]
fn decodes_across_chunk_boundaries() {
    let o = &samples()[1];
    let wire = o.encode_to_vec();
    // Inside the key, inside the length prefix, inside the first float, deep in the block, and
    // in the fields after it.
    for at in [1, 2, 3, 5, 6, 1000, 4 * 36 * 64 + 2, wire.len() - 3] {
        let back = Observation::decode(split(&wire, at)).unwrap();
        same(&back, &derived(o));
    }
}

#[test]
fn malformed_blocks_fail_as_prost_fails() {
    let good = samples()[1].encode_to_vec();
    let mut cases: Vec<Vec<u8>> = vec![
        // Packed length 5: not a whole number of floats.
        vec![0x0a, 5, 0, 0, 128, 63, 1],
        // Length beyond the buffer.
        vec![0x0a, 200, 1, 0, 0, 128, 63],
        // Truncated length prefix.
        vec![0x0a, 0x80],
        // The first field cut short.
        good[..good.len() / 2].to_vec(),
    ];
    // A length prefix of eleven bytes (an invalid varint).
    cases.push([vec![0x0a], vec![0xff; 10], vec![1]].concat());
    for wire in cases {
        let ours = Observation::decode(wire.as_slice()).unwrap_err();
        let theirs = Derived::decode(wire.as_slice()).unwrap_err();
        // The message names the struct (ours is `Observation`, the mirror `Derived`).
        assert_eq!(
            ours.to_string().replace("Observation", "Derived"),
            theirs.to_string(),
            "{wire:?}"
        );
    }
}

#[test]
fn a_step_request_carries_it() {
    let request = StepRequest {
        episode_id: "ep-1".into(),
        observation: Some(samples()[1].clone()),
        return_attention: true,
        step: 3,
    };
    let back = StepRequest::decode(request.encode_to_vec().as_slice()).unwrap();
    assert_eq!(back, request);
    let mut cleared = samples()[1].clone();
    cleared.clear();
    assert_eq!(cleared, Observation::default());
}
