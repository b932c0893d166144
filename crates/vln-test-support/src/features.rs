//! Deterministic synthetic features, so tests need no feature file.

use std::borrow::Cow;

use vln_env::{EnvError, FeatureSource};

/// Pseudo-random features per (scan, viewpoint): an FNV-1a hash of the pair seeds a xorshift
/// stream of `36 x dim` values in [0, 1). The same pair always gives the same panorama.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HashFeatures {
    /// Floats per view.
    pub dim: usize,
}

impl HashFeatures {
    /// Features of `dim` floats per view.
    pub fn new(dim: usize) -> Self {
        Self { dim }
    }
}

impl FeatureSource for HashFeatures {
    fn dim(&self) -> usize {
        self.dim
    }

    fn view_features(&self, scan: &str, viewpoint: &str) -> Result<Cow<'_, [f32]>, EnvError> {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in scan.bytes().chain([b'/']).chain(viewpoint.bytes()) {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
        Ok(Cow::Owned(
            (0..36 * self.dim)
                .map(|_| {
                    h ^= h << 13;
                    h ^= h >> 7;
                    h ^= h << 17;
                    (h >> 40) as f32 / (1u64 << 24) as f32
                })
                .collect(),
        ))
    }
}
