//! Helpers shared by the server's tests (`server/tests`) and the end-to-end tests (`tests/`),
//! kept in one place so every test walks, compares and scrapes the same way. A
//! dev-dependency only.

pub mod compare;
pub mod features;
pub mod metrics;
pub mod rpc;
pub mod walk;
pub mod world;

pub use compare::max_abs_diff;
pub use features::HashFeatures;
pub use walk::first_candidate_walk;
pub use world::val_seen;
