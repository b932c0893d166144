//! Several feature stores read as one, each scan from the store that holds it: a world's own
//! features with the stores of its re-laid houses beside them.

use std::borrow::Cow;
use std::collections::HashMap;

use super::{FeatureSource, FeatureStore};
use crate::error::{EnvError, Result};

/// Feature stores of one dimension, routed by scan; a scan lives in exactly one of them.
#[derive(Debug)]
pub struct ChainedFeatures {
    stores: Vec<FeatureStore>,
    by_scan: HashMap<String, usize>,
    dim: usize,
}

impl ChainedFeatures {
    /// Chains `stores`. Errors when there is none, when their dimensions differ, or when two
    /// of them hold the same scan (which store answers would be ambiguous).
    pub fn new(stores: Vec<FeatureStore>) -> Result<Self> {
        let dim = stores
            .first()
            .map(FeatureStore::dim)
            .ok_or_else(|| EnvError::Features("chained features: no store".into()))?;
        let mut by_scan: HashMap<String, usize> = HashMap::new();
        for (i, store) in stores.iter().enumerate() {
            if store.dim() != dim {
                return Err(EnvError::Features(format!(
                    "{}: views have {} floats, but {} has {dim}; chained stores must agree",
                    store.path().display(),
                    store.dim(),
                    stores[0].path().display()
                )));
            }
            for scan in store.scans() {
                if let Some(j) = by_scan.insert(scan.to_string(), i) {
                    return Err(EnvError::Features(format!(
                        "scan '{scan}' is in both {} and {}; a chained scan must live in one store",
                        stores[j].path().display(),
                        store.path().display()
                    )));
                }
            }
        }
        Ok(Self {
            stores,
            by_scan,
            dim,
        })
    }

    /// The chained stores, in order.
    pub fn stores(&self) -> &[FeatureStore] {
        &self.stores
    }
}

impl FeatureSource for ChainedFeatures {
    fn dim(&self) -> usize {
        self.dim
    }

    fn view_features(&self, scan: &str, viewpoint: &str) -> Result<Cow<'_, [f32]>> {
        match self.by_scan.get(scan) {
            Some(&i) => self.stores[i].view_features(scan, viewpoint),
            None => Err(EnvError::Features(format!(
                "no features for scan '{scan}' viewpoint '{viewpoint}' in any of {} chained \
                 stores ({})",
                self.stores.len(),
                self.stores
                    .iter()
                    .map(|s| s.path().display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::{panorama_len, FeatureStoreWriter, StorePrecision};

    fn store(
        dir: &std::path::Path,
        name: &str,
        dim: usize,
        rows: &[(&str, &str, f32)],
    ) -> FeatureStore {
        let path = dir.join(name);
        let mut w = FeatureStoreWriter::create(&path, dim, StorePrecision::F32).expect("create");
        for (scan, vp, v) in rows {
            w.add(scan, vp, &vec![*v; panorama_len(dim)]).expect("add");
        }
        w.finish().expect("finish");
        FeatureStore::open(&path).expect("open")
    }

    #[test]
    fn each_scan_is_read_from_the_store_that_holds_it() {
        let dir = tempfile::tempdir().expect("tmp");
        let a = store(dir.path(), "a", 2, &[("s", "v1", 1.0), ("s", "v2", 2.0)]);
        let b = store(dir.path(), "b", 2, &[("s~1", "v1", 3.0)]);
        let chain = ChainedFeatures::new(vec![a, b]).expect("chain");
        assert_eq!(chain.dim(), 2);
        assert_eq!(chain.stores().len(), 2);
        let read = |scan: &str, vp: &str| chain.view_features(scan, vp).map(|r| r[0]);
        assert_eq!(read("s", "v1").expect("a"), 1.0);
        assert_eq!(read("s", "v2").expect("a"), 2.0);
        assert_eq!(read("s~1", "v1").expect("b"), 3.0);
        let e = read("s~1", "v2").expect_err("no such viewpoint");
        assert!(e.to_string().contains("v2"), "{e}");
        let e = read("t", "v1").expect_err("no such scan");
        assert!(
            e.to_string().contains("'t'") && e.to_string().contains("2 chained"),
            "{e}"
        );
    }

    #[test]
    fn stores_that_disagree_or_overlap_are_refused() {
        let dir = tempfile::tempdir().expect("tmp");
        let a = store(dir.path(), "a", 2, &[("s", "v1", 1.0)]);
        let wide = store(dir.path(), "wide", 3, &[("t", "v1", 1.0)]);
        let e = ChainedFeatures::new(vec![a, wide]).expect_err("dims differ");
        assert!(e.to_string().contains("3 floats"), "{e}");
        let a = store(dir.path(), "a2", 2, &[("s", "v1", 1.0)]);
        let again = store(dir.path(), "again", 2, &[("s", "v9", 1.0)]);
        let e = ChainedFeatures::new(vec![a, again]).expect_err("a scan in two stores");
        assert!(e.to_string().contains("scan 's'"), "{e}");
        let e = ChainedFeatures::new(Vec::new()).expect_err("empty");
        assert!(e.to_string().contains("no store"), "{e}");
    }
}
