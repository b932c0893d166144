//! `vln.v1.Observation`, written by hand instead of generated: the same fields, the same wire
//! format and the same errors as prost's derive, but the packed `features` (36 x D floats,
//! 295 KB at D = 2048, in every by-value step) are encoded and decoded as one block copy of
//! little-endian bytes instead of one `put_f32_le` / `get_f32_le` per float. Every other field,
//! and any `features` encoding the fast path does not take (unpacked floats, a length that is
//! not a multiple of four, a length prefix split across buffer chunks), goes through prost's
//! own encoding functions. The build points prost at this type (`extern_path`), so the
//! generated `StepRequest` and the tonic stubs use it.

use prost::bytes::{Buf, BufMut};
use prost::encoding::{self, DecodeContext, WireType};
use prost::DecodeError;

use crate::v1::{Candidate, ViewpointRef};

/// What the agent sees at its current viewpoint. The panorama comes either by value
/// (`features`, the default) or by reference (`viewpoint`, for clients that share the server's
/// feature store): exactly one of the two must be set.
#[derive(Clone, PartialEq, Default, Debug)]
pub struct Observation {
    /// 36 x D visual features, view-major in the standard view order (D from GetModelInfo).
    /// Leave empty when `viewpoint` is set.
    pub features: Vec<f32>,
    /// The agent's heading, radians.
    pub heading: f32,
    /// The agent's elevation, radians.
    pub elevation: f32,
    /// The navigable candidates; may be empty (STOP is then the only choice).
    pub candidates: Vec<Candidate>,
    /// The panorama by reference: the server reads the 36 x D features of this viewpoint from
    /// its feature store instead of `features`.
    pub viewpoint: Option<ViewpointRef>,
}

const FEATURES: u32 = 1;
const HEADING: u32 = 2;
const ELEVATION: u32 = 3;
const CANDIDATES: u32 = 4;
const VIEWPOINT: u32 = 5;

impl prost::Message for Observation {
    fn encode_raw(&self, buf: &mut impl BufMut) {
        encode_packed_floats(FEATURES, &self.features, buf);
        // proto3 leaves fields at their default out, as prost's derive does.
        if self.heading != 0.0 {
            encoding::float::encode(HEADING, &self.heading, buf);
        }
        if self.elevation != 0.0 {
            encoding::float::encode(ELEVATION, &self.elevation, buf);
        }
        for candidate in &self.candidates {
            encoding::message::encode(CANDIDATES, candidate, buf);
        }
        if let Some(viewpoint) = &self.viewpoint {
            encoding::message::encode(VIEWPOINT, viewpoint, buf);
        }
    }

    fn merge_field(
        &mut self,
        tag: u32,
        wire_type: WireType,
        buf: &mut impl Buf,
        ctx: DecodeContext,
    ) -> Result<(), DecodeError> {
        let named = |field: &'static str| {
            move |mut error: DecodeError| {
                error.push("Observation", field);
                error
            }
        };
        match tag {
            FEATURES => merge_packed_floats(wire_type, &mut self.features, buf, ctx)
                .map_err(named("features")),
            HEADING => encoding::float::merge(wire_type, &mut self.heading, buf, ctx)
                .map_err(named("heading")),
            ELEVATION => encoding::float::merge(wire_type, &mut self.elevation, buf, ctx)
                .map_err(named("elevation")),
            CANDIDATES => {
                encoding::message::merge_repeated(wire_type, &mut self.candidates, buf, ctx)
                    .map_err(named("candidates"))
            }
            VIEWPOINT => encoding::message::merge(
                wire_type,
                self.viewpoint.get_or_insert_with(Default::default),
                buf,
                ctx,
            )
            .map_err(named("viewpoint")),
            _ => encoding::skip_field(wire_type, tag, buf, ctx),
        }
    }

    fn encoded_len(&self) -> usize {
        let angle = |tag: u32, v: &f32| {
            if *v != 0.0 {
                encoding::float::encoded_len(tag, v)
            } else {
                0
            }
        };
        encoding::float::encoded_len_packed(FEATURES, &self.features)
            + angle(HEADING, &self.heading)
            + angle(ELEVATION, &self.elevation)
            + encoding::message::encoded_len_repeated(CANDIDATES, &self.candidates)
            + self
                .viewpoint
                .as_ref()
                .map_or(0, |v| encoding::message::encoded_len(VIEWPOINT, v))
    }

    fn clear(&mut self) {
        self.features.clear();
        self.heading = 0.0;
        self.elevation = 0.0;
        self.candidates.clear();
        self.viewpoint = None;
    }
}

/// prost's `float::encode_packed`, the values written as one block on little-endian targets.
fn encode_packed_floats(tag: u32, values: &[f32], buf: &mut impl BufMut) {
    if values.is_empty() {
        return;
    }
    encoding::encode_key(tag, WireType::LengthDelimited, buf);
    encoding::encode_varint(values.len() as u64 * 4, buf);
    if cfg!(target_endian = "little") {
        buf.put_slice(bytemuck::cast_slice(values));
    } else {
        values.iter().for_each(|v| buf.put_f32_le(*v));
    }
}

/// prost's `float::merge_repeated`: a packed block whose length prefix lies in the current
/// chunk and whose length is a whole number of floats within the buffer is copied in one go;
/// anything else (unpacked, malformed, split prefix) goes to prost, with prost's errors.
fn merge_packed_floats(
    wire_type: WireType,
    values: &mut Vec<f32>,
    buf: &mut impl Buf,
    ctx: DecodeContext,
) -> Result<(), DecodeError> {
    if wire_type == WireType::LengthDelimited {
        let chunk = buf.chunk();
        let mut rest = chunk;
        if let Ok(len) = encoding::decode_varint(&mut rest) {
            let prefix = chunk.len() - rest.len();
            let len = usize::try_from(len).ok();
            if let Some(len) = len.filter(|&l| l % 4 == 0 && l <= buf.remaining() - prefix) {
                buf.advance(prefix);
                let old = values.len();
                values.resize(old + len / 4, 0.0);
                let block = &mut values[old..];
                buf.copy_to_slice(bytemuck::cast_slice_mut(block));
                if cfg!(target_endian = "big") {
                    block
                        .iter_mut()
                        .for_each(|v| *v = f32::from_bits(u32::from_le(v.to_bits())));
                }
                return Ok(());
            }
        }
    }
    encoding::float::merge_repeated(wire_type, values, buf, ctx)
}
