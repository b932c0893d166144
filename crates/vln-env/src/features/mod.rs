//! Panorama features: 36 views x D floats per viewpoint.
//!
//! [`FeatureSource`] is what the rest of the system reads from; [`FeatureStore`] is the
//! project's memory-mapped binary store (f32 or f16), filled from the standard precomputed
//! TSV by [`convert_tsv`] or written directly with [`FeatureStoreWriter`].

mod chain;
mod memory;
mod store;
mod tsv;

use std::borrow::Cow;

pub use chain::ChainedFeatures;
pub use memory::InMemoryFeatures;
pub use store::{FeatureStore, FeatureStoreWriter, StorePrecision, STORE_MAGIC, STORE_VERSION};
pub use tsv::{convert_tsv, export_tsv, tsv_line, TsvReader, TsvRecord};

use crate::error::Result;
use crate::panorama::VIEWS;

/// Anything that yields the 36-view features of a viewpoint.
pub trait FeatureSource: Send + Sync {
    /// Feature dimension D of one view.
    fn dim(&self) -> usize;

    /// The `36 * dim()` features of a viewpoint, view-major (view `v` at `v*dim..(v+1)*dim`).
    ///
    /// Errors name the scan and viewpoint when they are not in the source.
    fn view_features(&self, scan: &str, viewpoint: &str) -> Result<Cow<'_, [f32]>>;
}

/// Number of floats of one viewpoint's panorama: `36 * dim`.
pub fn panorama_len(dim: usize) -> usize {
    VIEWS * dim
}
