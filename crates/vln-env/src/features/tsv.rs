//! The standard precomputed panorama-feature TSV, read one line at a time.
//!
//! Each line holds `scanId, viewpointId, image_w, image_h, vfov, features`, tab separated, where
//! `features` is the base64 of `36 x D` little-endian float32 (view-major). D is inferred from
//! the first line (or checked against the caller's). A first line starting with `scanId` is
//! taken as a header and skipped.

use std::io::BufRead;
use std::path::Path;

use base64::Engine;

use super::store::{FeatureStoreWriter, StorePrecision};
use crate::data::open_maybe_gz;
use crate::error::{EnvError, Result};
use crate::panorama::VIEWS;

/// One viewpoint of a feature TSV.
#[derive(Debug, Clone, PartialEq)]
pub struct TsvRecord {
    /// Scan id.
    pub scan: String,
    /// Viewpoint id.
    pub viewpoint: String,
    /// Image width in pixels.
    pub image_w: u32,
    /// Image height in pixels.
    pub image_h: u32,
    /// Vertical field of view in degrees.
    pub vfov: f64,
    /// `36 * dim` floats, view-major.
    pub features: Vec<f32>,
}

/// Streams [`TsvRecord`]s from a reader, one line at a time.
pub struct TsvReader<R> {
    input: R,
    name: String,
    dim: Option<usize>,
    line: String,
    line_no: usize,
    bytes: Vec<u8>,
}

impl TsvReader<Box<dyn BufRead + Send>> {
    /// Opens a TSV file (`.gz` is gunzipped on the fly); `dim` checks D when given.
    pub fn open(path: &Path, dim: Option<usize>) -> Result<Self> {
        Ok(Self::new(
            open_maybe_gz(path)?,
            &path.display().to_string(),
            dim,
        ))
    }
}

impl<R: BufRead> TsvReader<R> {
    /// Reads from `input`; `name` is used in error messages; `dim` checks D when given.
    pub fn new(input: R, name: &str, dim: Option<usize>) -> Self {
        TsvReader {
            input,
            name: name.to_string(),
            dim,
            line: String::new(),
            line_no: 0,
            bytes: Vec::new(),
        }
    }

    /// The feature dimension D (known once the first record was read, or given).
    pub fn dim(&self) -> Option<usize> {
        self.dim
    }

    /// The next record, `Ok(None)` at the end.
    pub fn next_record(&mut self) -> Result<Option<TsvRecord>> {
        loop {
            self.line.clear();
            let n = self
                .input
                .read_line(&mut self.line)
                .map_err(|e| EnvError::Features(format!("{}: {e}", self.name)))?;
            if n == 0 {
                return Ok(None);
            }
            self.line_no += 1;
            let text = self.line.trim_end_matches(['\n', '\r']);
            if text.is_empty() || (self.line_no == 1 && text.starts_with("scanId")) {
                continue;
            }
            return self.parse_line().map(Some);
        }
    }

    fn parse_line(&mut self) -> Result<TsvRecord> {
        let at = format!("{} line {}", self.name, self.line_no);
        let text = self.line.trim_end_matches(['\n', '\r']);
        let fields: Vec<&str> = text.split('\t').collect();
        if fields.len() != 6 {
            return Err(EnvError::Features(format!(
                "{at}: {} tab-separated fields, expected 6 (scanId, viewpointId, image_w, image_h, vfov, features)",
                fields.len()
            )));
        }
        let (scan, viewpoint) = (fields[0], fields[1]);
        let int = |i: usize, name: &str| -> Result<u32> {
            fields[i].trim().parse().map_err(|_| {
                EnvError::Features(format!(
                    "{at}: {name} '{}' is not a whole number",
                    fields[i]
                ))
            })
        };
        let image_w = int(2, "image_w")?;
        let image_h = int(3, "image_h")?;
        let vfov: f64 = fields[4].trim().parse().map_err(|_| {
            EnvError::Features(format!("{at}: vfov '{}' is not a number", fields[4]))
        })?;
        self.bytes.clear();
        base64::engine::general_purpose::STANDARD
            .decode_vec(fields[5].trim(), &mut self.bytes)
            .map_err(|e| {
                EnvError::Features(format!(
                    "{at}: viewpoint '{viewpoint}': features are not valid base64: {e}"
                ))
            })?;
        let floats = self.bytes.len() / 4;
        if !self.bytes.len().is_multiple_of(4) || !floats.is_multiple_of(VIEWS) || floats == 0 {
            return Err(EnvError::Features(format!(
                "{at}: viewpoint '{viewpoint}': {} feature bytes, expected a multiple of {} (36 views x 4-byte floats)",
                self.bytes.len(),
                VIEWS * 4
            )));
        }
        let dim = floats / VIEWS;
        match self.dim {
            Some(d) if d != dim => {
                return Err(EnvError::Features(format!(
                    "{at}: viewpoint '{viewpoint}': {floats} floats (36 x {dim}), expected 36 x {d}"
                )))
            }
            Some(_) => {}
            None => self.dim = Some(dim),
        }
        let features = self
            .bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Ok(TsvRecord {
            scan: scan.to_string(),
            viewpoint: viewpoint.to_string(),
            image_w,
            image_h,
            vfov,
            features,
        })
    }
}

impl<R: BufRead> Iterator for TsvReader<R> {
    type Item = Result<TsvRecord>;
    fn next(&mut self) -> Option<Self::Item> {
        self.next_record().transpose()
    }
}

/// Converts a feature TSV into a [`FeatureStore`](super::FeatureStore), streaming; returns
/// the number of viewpoints written.
pub fn convert_tsv(tsv: &Path, out: &Path, precision: StorePrecision) -> Result<usize> {
    let mut reader = TsvReader::open(tsv, None)?;
    let Some(first) = reader.next_record()? else {
        return Err(EnvError::Features(format!(
            "{}: no feature lines",
            tsv.display()
        )));
    };
    let dim = first.features.len() / VIEWS;
    let mut writer = FeatureStoreWriter::create(out, dim, precision)?;
    writer.add(&first.scan, &first.viewpoint, &first.features)?;
    while let Some(rec) = reader.next_record()? {
        writer.add(&rec.scan, &rec.viewpoint, &rec.features)?;
    }
    let n = writer.len();
    writer.finish()?;
    Ok(n)
}

/// The standard camera values written with every exported line: the Matterport3D simulator's
/// 640 x 480 views with a 60-degree vertical field of view.
const EXPORT_CAMERA: (u32, u32, f64) = (640, 480, 60.0);

/// One line of the standard TSV (`scanId, viewpointId, image_w, image_h, vfov, features`,
/// tab separated, newline terminated) for `36 x D` floats, the inverse of [`TsvReader`].
pub fn tsv_line(scan: &str, viewpoint: &str, features: &[f32]) -> String {
    let bytes: Vec<u8> = features.iter().flat_map(|f| f.to_le_bytes()).collect();
    let b64 = base64::engine::general_purpose::STANDARD.encode(bytes);
    let (w, h, vfov) = EXPORT_CAMERA;
    format!("{scan}\t{viewpoint}\t{w}\t{h}\t{vfov}\t{b64}\n")
}

/// Writes the viewpoints of `store` as a standard feature TSV (`.gz` compresses), only those
/// of `scans` when it is not empty, in the store's order; returns the number of lines.
/// Stored f16 values are written as the f32 they read back as, so converting the TSV again
/// gives the same features.
pub fn export_tsv(store: &super::FeatureStore, out: &Path, scans: &[String]) -> Result<usize> {
    use super::FeatureSource;
    use std::io::Write;
    let file = std::fs::File::create(out).map_err(|e| EnvError::io(out, e))?;
    let mut sink: Box<dyn Write> = if out.extension().is_some_and(|e| e == "gz") {
        Box::new(flate2::write::GzEncoder::new(
            file,
            flate2::Compression::default(),
        ))
    } else {
        Box::new(std::io::BufWriter::new(file))
    };
    let write = |e: std::io::Error| EnvError::io(out, e);
    let mut lines = 0;
    for (scan, viewpoint) in store.keys() {
        if !scans.is_empty() && !scans.iter().any(|w| w == scan) {
            continue;
        }
        let features = store.view_features(scan, viewpoint)?;
        sink.write_all(tsv_line(scan, viewpoint, &features).as_bytes())
            .map_err(write)?;
        lines += 1;
    }
    sink.flush().map_err(write)?;
    drop(sink);
    Ok(lines)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::{FeatureSource, FeatureStore};

    fn line(scan: &str, vp: &str, floats: &[f32]) -> String {
        let bytes: Vec<u8> = floats.iter().flat_map(|f| f.to_le_bytes()).collect();
        let b64 = base64::engine::general_purpose::STANDARD.encode(bytes);
        format!("{scan}\t{vp}\t640\t480\t60\t{b64}\n")
    }

    fn floats(seed: f32, dim: usize) -> Vec<f32> {
        (0..36 * dim)
            .map(|i| seed * 100.0 + i as f32 / 7.0)
            .collect()
    }

    #[test]
    fn exported_lines_read_back_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let store_path = dir.path().join("f.store");
        let mut w = FeatureStoreWriter::create(&store_path, 3, StorePrecision::F16).unwrap();
        w.add("s1", "a", &floats(0.25, 3)).unwrap();
        w.add("s2", "b", &floats(0.5, 3)).unwrap();
        w.add("s1", "c", &floats(0.75, 3)).unwrap();
        w.finish().unwrap();
        let store = FeatureStore::open(&store_path).unwrap();
        for name in ["all.tsv", "all.tsv.gz"] {
            let out = dir.path().join(name);
            assert_eq!(export_tsv(&store, &out, &[]).unwrap(), 3);
            let recs: Vec<TsvRecord> = TsvReader::open(&out, Some(3))
                .unwrap()
                .collect::<Result<_>>()
                .unwrap();
            assert_eq!(recs.len(), 3);
            for r in &recs {
                // the f16 store's values, widened, bit for bit
                let stored = store.view_features(&r.scan, &r.viewpoint).unwrap();
                assert_eq!(r.features, stored.as_ref());
                assert_eq!((r.image_w, r.image_h, r.vfov), (640, 480, 60.0));
            }
        }
        let out = dir.path().join("s1.tsv");
        assert_eq!(export_tsv(&store, &out, &["s1".to_string()]).unwrap(), 2);
        let text = std::fs::read_to_string(&out).unwrap();
        assert!(text.lines().all(|l| l.starts_with("s1\t")), "{text}");
    }

    #[test]
    fn reads_records_and_infers_dim() {
        let text = format!(
            "{}{}",
            line("s", "a", &floats(1.0, 4)),
            line("s", "b", &floats(2.0, 4))
        );
        let recs: Vec<TsvRecord> = TsvReader::new(text.as_bytes(), "t.tsv", None)
            .collect::<Result<_>>()
            .unwrap();
        assert_eq!(recs.len(), 2);
        assert_eq!(recs[1].viewpoint, "b");
        assert_eq!(
            (recs[0].image_w, recs[0].image_h, recs[0].vfov),
            (640, 480, 60.0)
        );
        assert_eq!(recs[1].features, floats(2.0, 4));
    }

    #[test]
    fn bad_lines_name_line_and_viewpoint() {
        let text = format!(
            "{}{}",
            line("s", "a", &floats(1.0, 4)),
            line("s", "b", &floats(1.0, 5))
        );
        let mut r = TsvReader::new(text.as_bytes(), "t.tsv", None);
        r.next_record().unwrap();
        let e = r.next_record().unwrap_err().to_string();
        assert!(
            e.contains("t.tsv line 2") && e.contains("'b'") && e.contains("36 x 4"),
            "{e}"
        );

        let e = TsvReader::new("s\ta\t640\n".as_bytes(), "t.tsv", None)
            .next_record()
            .unwrap_err()
            .to_string();
        assert!(e.contains("3 tab-separated fields"), "{e}");
        let e = TsvReader::new("s\ta\t640\t480\t60\t@@@\n".as_bytes(), "t.tsv", None)
            .next_record()
            .unwrap_err()
            .to_string();
        assert!(e.contains("base64"), "{e}");
        let e = TsvReader::new(line("s", "a", &floats(1.0, 4)).as_bytes(), "t.tsv", Some(8))
            .next_record()
            .unwrap_err()
            .to_string();
        assert!(e.contains("expected 36 x 8"), "{e}");
    }

    #[test]
    fn converts_a_tsv_file_into_a_store() {
        let dir = tempfile::tempdir().unwrap();
        let tsv = dir.path().join("feat.tsv");
        let mut text = "scanId\tviewpointId\timage_w\timage_h\tvfov\tfeatures\n".to_string();
        for (i, vp) in ["a", "b", "c"].iter().enumerate() {
            text.push_str(&line("scan1", vp, &floats(i as f32, 3)));
        }
        std::fs::write(&tsv, text).unwrap();
        let out = dir.path().join("feat.bin");
        assert_eq!(convert_tsv(&tsv, &out, StorePrecision::F32).unwrap(), 3);
        let store = FeatureStore::open(&out).unwrap();
        assert_eq!(store.dim(), 3);
        assert_eq!(
            &*store.view_features("scan1", "c").unwrap(),
            floats(2.0, 3).as_slice()
        );
    }
}
