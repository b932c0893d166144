//! Observations by reference: the feature store of `--features`, from which a Step whose
//! observation names its viewpoint (`Observation.viewpoint`) gets its 36 x D features, so
//! simulator clients that share the store need not send them.

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use vln_env::FeatureStore;

use crate::error::{Result, ServiceError};
use crate::validate::VIEWS;

/// The field a by-reference observation names.
pub const FIELD: &str = "observation.viewpoint";

/// The server's feature store: the one `vln-client features convert` or `vln-client benchmark
/// generate` writes (memory-mapped, f32 or f16 rows of 36 x D floats). Every row is checked
/// for non-finite values the first time it is read (one bit per row remembers it), so the
/// steps that follow pay only the read.
#[derive(Debug)]
pub struct ViewpointFeatures {
    store: FeatureStore,
    dim: usize,
    checked: Vec<AtomicU64>,
}

impl ViewpointFeatures {
    /// Opens the store at `path` for a model with `dim` floats per view; refuses a store
    /// whose rows have another size.
    pub fn open(path: &Path, dim: usize) -> std::result::Result<Self, String> {
        let store = FeatureStore::open(path).map_err(|e| format!("--features: {e}"))?;
        let stored = vln_env::FeatureSource::dim(&store);
        if stored != dim {
            return Err(format!(
                "--features: {} holds {stored} floats per view but the model reads {dim}",
                path.display()
            ));
        }
        let checked = (0..store.len().div_ceil(64))
            .map(|_| AtomicU64::new(0))
            .collect();
        Ok(Self {
            store,
            dim,
            checked,
        })
    }

    /// Viewpoints in the store.
    pub fn len(&self) -> usize {
        self.store.len()
    }

    /// True when the store holds no viewpoint.
    pub fn is_empty(&self) -> bool {
        self.store.is_empty()
    }

    /// The 36 x D finite features of a viewpoint, view-major, as f32 (f16 stores are
    /// widened). An empty id is INVALID_ARGUMENT; a viewpoint the store lacks is NOT_FOUND; a
    /// row holding NaN or infinity is INTERNAL (a damaged store is the server's fault).
    pub fn read(&self, viewpoint: &vln_api::ViewpointRef) -> Result<Vec<f32>> {
        let row = self.row(viewpoint)?;
        let features = self.store.read_row_vec(row);
        debug_assert_eq!(features.len(), VIEWS * self.dim);
        self.check_once(row, viewpoint, &features)?;
        Ok(features)
    }

    /// The D features of each of `views` (each `< 36`) of a viewpoint, one view after the
    /// other: what a step reads, its candidates' views, without widening the other views of
    /// the panorama. The same errors as [`ViewpointFeatures::read`]; a row's first read checks
    /// all of it, so a damaged view is INTERNAL whichever views a step asks for.
    pub fn read_views(
        &self,
        viewpoint: &vln_api::ViewpointRef,
        views: &[usize],
    ) -> Result<Vec<f32>> {
        let row = self.row(viewpoint)?;
        if !self.is_checked(row) {
            let whole = self.store.read_row_vec(row);
            self.check_once(row, viewpoint, &whole)?;
            let d = self.dim;
            return Ok(views
                .iter()
                .flat_map(|&v| whole[v * d..(v + 1) * d].iter().copied())
                .collect());
        }
        Ok(self.store.read_row_views(row, views))
    }

    /// The store's row of a viewpoint: INVALID_ARGUMENT for an empty id, NOT_FOUND for one
    /// the store lacks.
    fn row(&self, viewpoint: &vln_api::ViewpointRef) -> Result<usize> {
        let (scan, id) = (viewpoint.scan.as_str(), viewpoint.viewpoint_id.as_str());
        if scan.is_empty() {
            return Err(ServiceError::invalid(
                format!("{FIELD}.scan"),
                "required: the scan id of the viewpoint",
            ));
        }
        if id.is_empty() {
            return Err(ServiceError::invalid(
                format!("{FIELD}.viewpoint_id"),
                "required: the viewpoint id within the scan",
            ));
        }
        self.store
            .row_index(scan, id)
            .ok_or_else(|| ServiceError::ViewpointNotFound {
                scan: scan.to_string(),
                viewpoint_id: id.to_string(),
            })
    }

    fn is_checked(&self, row: usize) -> bool {
        self.checked[row / 64].load(Ordering::Relaxed) & (1u64 << (row % 64)) != 0
    }

    /// Checks a whole row for non-finite values the first time it is read (INTERNAL: the
    /// store is damaged), then remembers that it passed.
    fn check_once(
        &self,
        row: usize,
        viewpoint: &vln_api::ViewpointRef,
        features: &[f32],
    ) -> Result<()> {
        if self.is_checked(row) {
            return Ok(());
        }
        // A fold, not an early exit, so that the check vectorizes.
        if !features.iter().fold(true, |ok, v| ok & v.is_finite()) {
            let i = features.iter().position(|v| !v.is_finite()).unwrap_or(0);
            return Err(ServiceError::Internal(format!(
                "the feature store holds a non-finite value for viewpoint {:?} of scan {:?} \
                 (view {}, element {})",
                viewpoint.viewpoint_id,
                viewpoint.scan,
                i / self.dim.max(1),
                i % self.dim.max(1)
            )));
        }
        self.checked[row / 64].fetch_or(1u64 << (row % 64), Ordering::Relaxed);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vln_env::{FeatureStoreWriter, StorePrecision};

    fn store(dir: &Path, dim: usize) -> std::path::PathBuf {
        let path = dir.join("f.store");
        let mut w = FeatureStoreWriter::create(&path, dim, StorePrecision::F16).unwrap();
        let row: Vec<f32> = (0..VIEWS * dim).map(|i| i as f32 * 0.25).collect();
        w.add("scan", "vp", &row).unwrap();
        w.finish().unwrap();
        path
    }

    fn at(scan: &str, id: &str) -> vln_api::ViewpointRef {
        vln_api::ViewpointRef {
            scan: scan.into(),
            viewpoint_id: id.into(),
        }
    }

    #[test]
    fn reads_a_stored_viewpoint_and_names_a_missing_one() {
        let dir = tempfile::tempdir().unwrap();
        let f = ViewpointFeatures::open(&store(dir.path(), 2), 2).unwrap();
        assert_eq!(f.len(), 1);
        let row = f.read(&at("scan", "vp")).unwrap();
        assert_eq!(row.len(), 72);
        assert_eq!((row[0], row[3], row[71]), (0.0, 0.75, 17.75));
        let e = f.read(&at("scan", "nope")).unwrap_err();
        assert_eq!(crate::status::code(&e), tonic::Code::NotFound);
        assert!(e.to_string().contains("\"nope\""), "{e}");
        let e = f.read(&at("", "vp")).unwrap_err();
        assert_eq!(
            e.to_string(),
            "observation.viewpoint.scan: required: the scan id of the viewpoint"
        );
    }

    #[test]
    fn a_row_with_a_non_finite_value_is_internal_every_time() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("nan.store");
        let mut w = FeatureStoreWriter::create(&path, 2, StorePrecision::F32).unwrap();
        let mut row = vec![0.5f32; VIEWS * 2];
        w.add("scan", "good", &row).unwrap();
        row[5] = f32::INFINITY;
        w.add("scan", "bad", &row).unwrap();
        w.finish().unwrap();
        let f = ViewpointFeatures::open(&path, 2).unwrap();
        for _ in 0..2 {
            assert_eq!(f.read(&at("scan", "good")).unwrap(), vec![0.5; VIEWS * 2]);
            let e = f.read(&at("scan", "bad")).unwrap_err();
            assert_eq!(crate::status::code(&e), tonic::Code::Internal);
            assert!(e.to_string().contains("(view 2, element 1)"), "{e}");
        }
    }

    #[test]
    fn read_views_gives_the_slices_of_the_whole_row_before_and_after_its_check() {
        let dir = tempfile::tempdir().unwrap();
        let f = ViewpointFeatures::open(&store(dir.path(), 3), 3).unwrap();
        let views = [20, 0, 35];
        // The first read of the row checks it whole; the second reads only the views.
        for round in 0..2 {
            assert_eq!(f.is_checked(0), round == 1, "round {round}");
            let got = f.read_views(&at("scan", "vp"), &views).unwrap();
            assert!(f.is_checked(0));
            let whole = f.read(&at("scan", "vp")).unwrap();
            let want: Vec<f32> = views
                .iter()
                .flat_map(|&v| whole[v * 3..(v + 1) * 3].to_vec())
                .collect();
            assert_eq!(got, want, "round {round}");
        }
        let e = f.read_views(&at("scan", "nope"), &views).unwrap_err();
        assert_eq!(crate::status::code(&e), tonic::Code::NotFound);
    }

    #[test]
    fn a_damaged_view_is_internal_even_when_a_step_reads_other_views() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("nan.store");
        let mut w = FeatureStoreWriter::create(&path, 2, StorePrecision::F32).unwrap();
        let mut row = vec![0.5f32; VIEWS * 2];
        row[2 * 30] = f32::NAN;
        w.add("scan", "bad", &row).unwrap();
        w.finish().unwrap();
        let f = ViewpointFeatures::open(&path, 2).unwrap();
        for _ in 0..2 {
            let e = f.read_views(&at("scan", "bad"), &[1, 2]).unwrap_err();
            assert_eq!(crate::status::code(&e), tonic::Code::Internal);
            assert!(e.to_string().contains("(view 30, element 0)"), "{e}");
        }
    }

    #[test]
    fn a_store_of_another_dimension_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let e = ViewpointFeatures::open(&store(dir.path(), 2), 4).unwrap_err();
        assert!(
            e.contains("holds 2 floats per view but the model reads 4"),
            "{e}"
        );
    }
}
