//! The client library behind `vln-client`: the client-side simulator ([`sim`]), the RPC
//! helpers ([`rpc`]) and the `replay`, `episode` and `load` subcommands.

pub mod episode;
pub mod error;
pub mod ghz_data;
pub mod health;
pub mod load;
pub mod replay;
pub mod rpc;
pub mod sim;
pub mod soak;
pub mod source;

pub use error::{ClientError, Result};
