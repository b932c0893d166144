//! A feature source held in memory (tests, small synthetic worlds).

use std::borrow::Cow;
use std::collections::HashMap;

use super::{panorama_len, FeatureSource};
use crate::error::{EnvError, Result};

/// Panorama features in a hash map, keyed by scan then viewpoint.
#[derive(Debug, Clone, Default)]
pub struct InMemoryFeatures {
    dim: usize,
    rows: HashMap<String, HashMap<String, Vec<f32>>>,
}

impl InMemoryFeatures {
    /// An empty source of dimension `dim`.
    pub fn new(dim: usize) -> Self {
        InMemoryFeatures {
            dim,
            rows: HashMap::new(),
        }
    }

    /// Adds (or replaces) one viewpoint's `36 * dim` features.
    pub fn insert(&mut self, scan: &str, viewpoint: &str, features: Vec<f32>) -> Result<()> {
        if features.len() != panorama_len(self.dim) {
            return Err(EnvError::Features(format!(
                "scan '{scan}' viewpoint '{viewpoint}': expected {} floats (36 x {}), got {}",
                panorama_len(self.dim),
                self.dim,
                features.len()
            )));
        }
        self.rows
            .entry(scan.to_string())
            .or_default()
            .insert(viewpoint.to_string(), features);
        Ok(())
    }

    /// Number of viewpoints held.
    pub fn len(&self) -> usize {
        self.rows.values().map(HashMap::len).sum()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl FeatureSource for InMemoryFeatures {
    fn dim(&self) -> usize {
        self.dim
    }

    fn view_features(&self, scan: &str, viewpoint: &str) -> Result<Cow<'_, [f32]>> {
        self.rows
            .get(scan)
            .and_then(|m| m.get(viewpoint))
            .map(|v| Cow::Borrowed(v.as_slice()))
            .ok_or_else(|| {
                EnvError::Features(format!(
                    "no features for scan '{scan}' viewpoint '{viewpoint}'"
                ))
            })
    }
}
