//! The `vln.v1` navigation API: prost messages and tonic stubs generated from
//! `proto/vln/v1/navigator.proto`, shared by the server, the client and the tests.
//!
//! ```no_run
//! use vln_api::navigator_client::NavigatorClient;
//! # async fn run() -> Result<(), Box<dyn std::error::Error>> {
//! let mut client = NavigatorClient::connect("http://127.0.0.1:50051").await?;
//! let info = client.get_model_info(vln_api::GetModelInfoRequest {}).await?.into_inner();
//! println!("{} {}", info.name, info.feature_size);
//! # Ok(()) }
//! ```

#![allow(missing_docs)]

/// Generated code for the `vln.v1` package.
pub mod v1 {
    tonic::include_proto!("vln.v1");
    pub use crate::observation::Observation;
}

pub mod observation;

pub use v1::*;

/// The encoded `FileDescriptorSet` of `vln.v1`, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/vln_v1_descriptor.bin"));

/// Fully qualified service name, as health checks and reflection name it.
pub const SERVICE_NAME: &str = "vln.v1.Navigator";

/// The request header that may carry the episode id (for proxies that route on it).
pub const EPISODE_ID_HEADER: &str = "x-episode-id";

/// The metadata key of a NOT_FOUND for an episode: what the replica knows of it, `unknown`
/// (neither it nor its session store has the episode: a client holding a resume token may
/// continue it), `ended` (EndEpisode or a closed stream, here or on another replica) or
/// `evicted` (idle TTL, lifetime, shutdown).
pub const EPISODE_STATE_KEY: &str = "vln-episode-state";
