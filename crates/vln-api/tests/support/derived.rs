//! `vln.v1.Observation` as prost's derive writes it: the independent implementation the
//! hand-written type is tested and benchmarked against.

use vln_api::{Candidate, ViewpointRef};

/// The proto's `Observation`, derived by prost.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Derived {
    #[prost(float, repeated, tag = "1")]
    pub features: Vec<f32>,
    #[prost(float, tag = "2")]
    pub heading: f32,
    #[prost(float, tag = "3")]
    pub elevation: f32,
    #[prost(message, repeated, tag = "4")]
    pub candidates: Vec<Candidate>,
    #[prost(message, optional, tag = "5")]
    pub viewpoint: Option<ViewpointRef>,
}

impl From<&vln_api::Observation> for Derived {
    fn from(o: &vln_api::Observation) -> Self {
        Derived {
            features: o.features.clone(),
            heading: o.heading,
            elevation: o.elevation,
            candidates: o.candidates.clone(),
            viewpoint: o.viewpoint.clone(),
        }
    }
}
