//! The project's binary feature store: a header, the rows, then an index; memory-mapped.
//!
//! Layout (all integers little-endian):
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 8 | magic `VLNFEAT\0` |
//! | 8 | 4 | version (1) |
//! | 12 | 4 | precision: 0 = f32, 1 = f16 |
//! | 16 | 8 | dim D (floats per view) |
//! | 24 | 8 | count N (viewpoints) |
//! | 32 | 8 | index offset |
//! | 40 | 8 | index length in bytes |
//! | 48 | 16 | reserved (zero) |
//! | 64 | N x 36 x D x (4 or 2) | rows, row `r` at `64 + r * row_bytes` |
//! | index offset | .. | N entries: u16 scan length, scan, u16 viewpoint length, viewpoint |
//!
//! The header's magic is written last, by [`FeatureStoreWriter::finish`], so an interrupted
//! write never opens as a valid store. Lookups go through a two-level hash map built at open
//! (scan, then viewpoint, both looked up by `&str`), so they are constant time and allocation
//! free; f32 rows are borrowed straight from the mapping, f16 rows are widened into a new vector.

use std::borrow::Cow;
use std::collections::HashMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use half::f16;
use memmap2::Mmap;

use super::{panorama_len, FeatureSource};
use crate::error::{EnvError, Result};
use crate::panorama::VIEWS;

/// The first eight bytes of a feature store.
pub const STORE_MAGIC: [u8; 8] = *b"VLNFEAT\0";
/// The store format version this crate reads and writes.
pub const STORE_VERSION: u32 = 1;
const HEADER_LEN: u64 = 64;

/// How a store keeps its floats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StorePrecision {
    /// 4 bytes a float, exact.
    F32,
    /// 2 bytes a float (IEEE half precision), half the size.
    F16,
}

impl StorePrecision {
    fn code(self) -> u32 {
        match self {
            StorePrecision::F32 => 0,
            StorePrecision::F16 => 1,
        }
    }

    fn from_code(code: u32) -> Option<Self> {
        match code {
            0 => Some(StorePrecision::F32),
            1 => Some(StorePrecision::F16),
            _ => None,
        }
    }

    /// Bytes per float.
    pub fn bytes(self) -> usize {
        match self {
            StorePrecision::F32 => 4,
            StorePrecision::F16 => 2,
        }
    }
}

impl std::str::FromStr for StorePrecision {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "f32" => Ok(StorePrecision::F32),
            "f16" => Ok(StorePrecision::F16),
            other => Err(EnvError::Invalid(format!(
                "precision '{other}': expected 'f32' or 'f16'"
            ))),
        }
    }
}

/// Writes a feature store row by row (nothing is held in memory but the index).
pub struct FeatureStoreWriter {
    path: PathBuf,
    out: BufWriter<File>,
    dim: usize,
    precision: StorePrecision,
    keys: Vec<(String, String)>,
    seen: HashMap<String, HashMap<String, ()>>,
    scratch: Vec<u8>,
}

impl FeatureStoreWriter {
    /// Creates (or truncates) `path` for a store of dimension `dim`.
    pub fn create(path: &Path, dim: usize, precision: StorePrecision) -> Result<Self> {
        if dim == 0 {
            return Err(EnvError::Features(format!(
                "{}: feature dimension must be at least 1",
                path.display()
            )));
        }
        let file = File::create(path).map_err(|e| EnvError::io(path, e))?;
        let mut out = BufWriter::with_capacity(1 << 20, file);
        out.write_all(&[0u8; HEADER_LEN as usize])
            .map_err(|e| EnvError::io(path, e))?;
        Ok(FeatureStoreWriter {
            path: path.to_path_buf(),
            out,
            dim,
            precision,
            keys: Vec::new(),
            seen: HashMap::new(),
            scratch: Vec::new(),
        })
    }

    /// Feature dimension of one view.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of viewpoints added so far.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// True when nothing was added yet.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Appends one viewpoint's `36 * dim` features (view-major).
    pub fn add(&mut self, scan: &str, viewpoint: &str, features: &[f32]) -> Result<()> {
        let expected = panorama_len(self.dim);
        if features.len() != expected {
            return Err(EnvError::Features(format!(
                "scan '{scan}' viewpoint '{viewpoint}': expected {expected} floats (36 x {}), got {}",
                self.dim,
                features.len()
            )));
        }
        if scan.len() > u16::MAX as usize || viewpoint.len() > u16::MAX as usize {
            return Err(EnvError::Features(format!(
                "scan '{scan}' viewpoint '{viewpoint}': ids longer than 65535 bytes"
            )));
        }
        let per_scan = self.seen.entry(scan.to_string()).or_default();
        if per_scan.insert(viewpoint.to_string(), ()).is_some() {
            return Err(EnvError::Features(format!(
                "scan '{scan}' viewpoint '{viewpoint}' added twice"
            )));
        }
        self.scratch.clear();
        match self.precision {
            StorePrecision::F32 => {
                for &x in features {
                    self.scratch.extend_from_slice(&x.to_le_bytes());
                }
            }
            StorePrecision::F16 => {
                for &x in features {
                    self.scratch
                        .extend_from_slice(&f16::from_f32(x).to_le_bytes());
                }
            }
        }
        self.out
            .write_all(&self.scratch)
            .map_err(|e| EnvError::io(&self.path, e))?;
        self.keys.push((scan.to_string(), viewpoint.to_string()));
        Ok(())
    }

    /// Writes the index and the header; the store is valid only after this returns.
    pub fn finish(mut self) -> Result<()> {
        let io = |e| EnvError::io(&self.path, e);
        let row_bytes = (panorama_len(self.dim) * self.precision.bytes()) as u64;
        let index_offset = HEADER_LEN + row_bytes * self.keys.len() as u64;
        let mut index = Vec::new();
        for (scan, vp) in &self.keys {
            index.extend_from_slice(&(scan.len() as u16).to_le_bytes());
            index.extend_from_slice(scan.as_bytes());
            index.extend_from_slice(&(vp.len() as u16).to_le_bytes());
            index.extend_from_slice(vp.as_bytes());
        }
        self.out.write_all(&index).map_err(io)?;
        let mut header = Vec::with_capacity(HEADER_LEN as usize);
        header.extend_from_slice(&STORE_MAGIC);
        header.extend_from_slice(&STORE_VERSION.to_le_bytes());
        header.extend_from_slice(&self.precision.code().to_le_bytes());
        header.extend_from_slice(&(self.dim as u64).to_le_bytes());
        header.extend_from_slice(&(self.keys.len() as u64).to_le_bytes());
        header.extend_from_slice(&index_offset.to_le_bytes());
        header.extend_from_slice(&(index.len() as u64).to_le_bytes());
        header.resize(HEADER_LEN as usize, 0);
        self.out.seek(SeekFrom::Start(0)).map_err(io)?;
        self.out.write_all(&header).map_err(io)?;
        let file = self.out.into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        Ok(())
    }
}

/// A memory-mapped feature store; see the module docs for the format.
pub struct FeatureStore {
    path: PathBuf,
    map: Mmap,
    dim: usize,
    precision: StorePrecision,
    row_bytes: usize,
    index: HashMap<String, HashMap<String, usize>>,
    keys: Vec<(String, String)>,
}

impl std::fmt::Debug for FeatureStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FeatureStore")
            .field("path", &self.path)
            .field("dim", &self.dim)
            .field("precision", &self.precision)
            .field("len", &self.keys.len())
            .finish()
    }
}

fn read_u32(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

fn read_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

impl FeatureStore {
    /// Opens and memory-maps a store, checking its header and index against the file size.
    pub fn open(path: &Path) -> Result<Self> {
        let bad = |msg: String| EnvError::Features(format!("{}: {msg}", path.display()));
        let file = File::open(path).map_err(|e| EnvError::io(path, e))?;
        // SAFETY: the mapping is read-only; the store is immutable once written. Truncating or
        // rewriting the file while it is open is outside this type's contract (as for any mmap).
        let map = unsafe { Mmap::map(&file) }.map_err(|e| EnvError::io(path, e))?;
        if map.len() < HEADER_LEN as usize || map[..8] != STORE_MAGIC {
            return Err(bad(
                "not a feature store (bad magic or incomplete write; expected a file made by \
                 FeatureStoreWriter or convert_tsv)"
                    .into(),
            ));
        }
        let version = read_u32(&map, 8);
        if version != STORE_VERSION {
            return Err(bad(format!(
                "store version {version}, this build reads version {STORE_VERSION}"
            )));
        }
        let precision = StorePrecision::from_code(read_u32(&map, 12))
            .ok_or_else(|| bad(format!("unknown precision code {}", read_u32(&map, 12))))?;
        let dim = read_u64(&map, 16) as usize;
        let count = read_u64(&map, 24) as usize;
        let index_offset = read_u64(&map, 32);
        let index_len = read_u64(&map, 40);
        let row_bytes = panorama_len(dim) * precision.bytes();
        let expected_offset = (row_bytes as u64)
            .checked_mul(count as u64)
            .and_then(|r| r.checked_add(HEADER_LEN));
        if dim == 0 || expected_offset != Some(index_offset) {
            return Err(bad(format!(
                "header says {count} rows of dim {dim} but the index starts at byte {index_offset}"
            )));
        }
        if index_offset.checked_add(index_len) != Some(map.len() as u64) {
            return Err(bad(format!(
                "file is {} bytes, header expects {} (truncated or corrupt)",
                map.len(),
                index_offset.saturating_add(index_len)
            )));
        }
        let mut index: HashMap<String, HashMap<String, usize>> = HashMap::new();
        let mut keys = Vec::with_capacity(count);
        let mut at = index_offset as usize;
        let end = map.len();
        let take_str = |at: &mut usize| -> Result<String> {
            if *at + 2 > end {
                return Err(bad("index truncated".into()));
            }
            let len = u16::from_le_bytes([map[*at], map[*at + 1]]) as usize;
            *at += 2;
            if *at + len > end {
                return Err(bad("index truncated".into()));
            }
            let s = std::str::from_utf8(&map[*at..*at + len])
                .map_err(|_| bad("index holds an id that is not UTF-8".into()))?
                .to_string();
            *at += len;
            Ok(s)
        };
        for row in 0..count {
            let scan = take_str(&mut at)?;
            let vp = take_str(&mut at)?;
            if index
                .entry(scan.clone())
                .or_default()
                .insert(vp.clone(), row)
                .is_some()
            {
                return Err(bad(format!(
                    "scan '{scan}' viewpoint '{vp}' appears twice in the index"
                )));
            }
            keys.push((scan, vp));
        }
        if at != end {
            return Err(bad("index has trailing bytes".into()));
        }
        Ok(FeatureStore {
            path: path.to_path_buf(),
            map,
            dim,
            precision,
            row_bytes,
            index,
            keys,
        })
    }

    /// Number of viewpoints in the store.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    /// The file the store was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// True when the store holds no viewpoint.
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// How the floats are stored.
    pub fn precision(&self) -> StorePrecision {
        self.precision
    }

    /// The (scan, viewpoint) of every row, in row order.
    pub fn keys(&self) -> impl Iterator<Item = (&str, &str)> {
        self.keys.iter().map(|(s, v)| (s.as_str(), v.as_str()))
    }

    /// The scans the store holds (each once, in no particular order).
    pub fn scans(&self) -> impl Iterator<Item = &str> {
        self.index.keys().map(String::as_str)
    }

    /// True when the store has features for the viewpoint.
    pub fn contains(&self, scan: &str, viewpoint: &str) -> bool {
        self.row_of(scan, viewpoint).is_some()
    }

    fn row_of(&self, scan: &str, viewpoint: &str) -> Option<usize> {
        self.index.get(scan)?.get(viewpoint).copied()
    }

    fn row_bytes_at(&self, row: usize) -> &[u8] {
        let start = HEADER_LEN as usize + row * self.row_bytes;
        &self.map[start..start + self.row_bytes]
    }
}

impl FeatureStore {
    /// Copies (f32) or widens (f16) a viewpoint's `36 * dim` features into `out`, without
    /// allocating: the way to fill a batch buffer.
    pub fn read_into(&self, scan: &str, viewpoint: &str, out: &mut [f32]) -> Result<()> {
        let expected = panorama_len(self.dim);
        if out.len() != expected {
            return Err(EnvError::Features(format!(
                "read_into scan '{scan}' viewpoint '{viewpoint}': output holds {} floats, expected {expected} (36 x {})",
                out.len(),
                self.dim
            )));
        }
        let row = self
            .row_of(scan, viewpoint)
            .ok_or_else(|| self.missing(scan, viewpoint))?;
        let bytes = self.row_bytes_at(row);
        match self.precision {
            StorePrecision::F32 => {
                for (o, c) in out.iter_mut().zip(bytes.chunks_exact(4)) {
                    *o = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                }
            }
            StorePrecision::F16 => widen_f16(bytes, out),
        }
        Ok(())
    }

    fn missing(&self, scan: &str, viewpoint: &str) -> EnvError {
        EnvError::Features(format!(
            "{}: no features for scan '{scan}' viewpoint '{viewpoint}'",
            self.path.display()
        ))
    }
}

impl FeatureStore {
    /// A viewpoint's `36 * dim` features as a new vector, written once (no zero fill first):
    /// what a server answering observations by reference needs per step.
    pub fn read_vec(&self, scan: &str, viewpoint: &str) -> Result<Vec<f32>> {
        let row = self
            .row_index(scan, viewpoint)
            .ok_or_else(|| self.missing(scan, viewpoint))?;
        Ok(self.read_row_vec(row))
    }

    /// The row of a viewpoint (`0..len()`, in [`FeatureStore::keys`] order), if stored.
    pub fn row_index(&self, scan: &str, viewpoint: &str) -> Option<usize> {
        self.row_of(scan, viewpoint)
    }

    /// [`FeatureStore::read_vec`] by row (from [`FeatureStore::row_index`]).
    ///
    /// # Panics
    /// When `row >= len()`.
    pub fn read_row_vec(&self, row: usize) -> Vec<f32> {
        assert!(
            row < self.len(),
            "row {row} of a store of {} rows",
            self.len()
        );
        let bytes = self.row_bytes_at(row);
        let n = panorama_len(self.dim);
        match self.precision {
            StorePrecision::F32 => bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            StorePrecision::F16 => {
                let mut out = Vec::with_capacity(n);
                // SAFETY: the row holds 2 * n bytes and `out` has room for n floats; all n are
                // written before the length is set.
                unsafe {
                    widen_f16_raw(bytes, out.as_mut_ptr(), n);
                    out.set_len(n);
                }
                out
            }
        }
    }
}

impl FeatureStore {
    /// The `dim` features of each view in `views` (each `< 36`) of row `row`, one after the
    /// other, as a new vector of `views.len() * dim` floats: what a step that reads only its
    /// candidates' views needs, a fraction of the whole panorama.
    ///
    /// # Panics
    /// When `row >= len()` or a view is `>= 36`.
    pub fn read_row_views(&self, row: usize, views: &[usize]) -> Vec<f32> {
        assert!(
            row < self.len(),
            "row {row} of a store of {} rows",
            self.len()
        );
        let bytes = self.row_bytes_at(row);
        let d = self.dim;
        let width = self.precision.bytes();
        let mut out: Vec<f32> = Vec::with_capacity(views.len() * d);
        for &v in views {
            assert!(v < VIEWS, "view {v} of a {VIEWS}-view panorama");
            let src = &bytes[v * d * width..(v + 1) * d * width];
            match self.precision {
                StorePrecision::F32 => out.extend(
                    src.chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
                ),
                StorePrecision::F16 => {
                    let at = out.len();
                    // SAFETY: `src` holds 2 * d bytes and `out` has room for d more floats
                    // (its capacity is views.len() * d); all d are written before the length
                    // is set.
                    unsafe {
                        widen_f16_raw(src, out.as_mut_ptr().add(at), d);
                        out.set_len(at + d);
                    }
                }
            }
        }
        out
    }
}

/// Little-endian f16 bytes to f32 (hardware conversion where the CPU has it).
fn widen_f16(bytes: &[u8], out: &mut [f32]) {
    let n = out.len().min(bytes.len() / 2);
    // SAFETY: `out` holds at least n floats and `bytes` at least 2 * n bytes.
    unsafe { widen_f16_raw(bytes, out.as_mut_ptr(), n) }
}

/// Widens the first `n` little-endian f16 values of `bytes` into `out[..n]`: AVX-512 (16 per
/// instruction) or F16C (8) where the CPU has them, else one at a time.
///
/// # Safety
/// `bytes` must hold at least `2 * n` bytes and `out` must be valid for `n` writes.
unsafe fn widen_f16_raw(bytes: &[u8], out: *mut f32, n: usize) {
    debug_assert!(bytes.len() >= 2 * n);
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return widen_avx512(bytes, out, n);
        }
        if std::arch::is_x86_feature_detected!("f16c") && std::arch::is_x86_feature_detected!("avx")
        {
            return widen_f16c(bytes, out, n);
        }
    }
    widen_scalar(bytes, out, 0, n);
}

/// Elements `from..n`, one at a time.
///
/// # Safety
/// As [`widen_f16_raw`].
unsafe fn widen_scalar(bytes: &[u8], out: *mut f32, from: usize, n: usize) {
    for i in from..n {
        let h = f16::from_le_bytes([bytes[2 * i], bytes[2 * i + 1]]);
        out.add(i).write(h.to_f32());
    }
}

/// # Safety
/// As [`widen_f16_raw`], on a CPU with AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn widen_avx512(bytes: &[u8], out: *mut f32, n: usize) {
    use std::arch::x86_64::{__m256i, _mm256_loadu_si256, _mm512_cvtph_ps, _mm512_storeu_ps};
    let src = bytes.as_ptr();
    let mut i = 0;
    while i + 16 <= n {
        let halves = _mm256_loadu_si256(src.add(2 * i) as *const __m256i);
        _mm512_storeu_ps(out.add(i), _mm512_cvtph_ps(halves));
        i += 16;
    }
    widen_scalar(bytes, out, i, n);
}

/// # Safety
/// As [`widen_f16_raw`], on a CPU with F16C and AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "f16c,avx")]
unsafe fn widen_f16c(bytes: &[u8], out: *mut f32, n: usize) {
    use std::arch::x86_64::{__m128i, _mm256_cvtph_ps, _mm256_storeu_ps, _mm_loadu_si128};
    let src = bytes.as_ptr();
    let mut i = 0;
    while i + 8 <= n {
        let halves = _mm_loadu_si128(src.add(2 * i) as *const __m128i);
        _mm256_storeu_ps(out.add(i), _mm256_cvtph_ps(halves));
        i += 8;
    }
    widen_scalar(bytes, out, i, n);
}

impl FeatureSource for FeatureStore {
    fn dim(&self) -> usize {
        self.dim
    }

    fn view_features(&self, scan: &str, viewpoint: &str) -> Result<Cow<'_, [f32]>> {
        let row = self
            .row_of(scan, viewpoint)
            .ok_or_else(|| self.missing(scan, viewpoint))?;
        let bytes = self.row_bytes_at(row);
        match self.precision {
            StorePrecision::F32 => {
                #[cfg(target_endian = "little")]
                {
                    // SAFETY: every bit pattern is a valid f32; align_to only yields the
                    // correctly aligned middle part (the whole row: the mapping is page aligned
                    // and rows start at multiples of 4 bytes).
                    let (pre, floats, post) = unsafe { bytes.align_to::<f32>() };
                    if pre.is_empty() && post.is_empty() {
                        return Ok(Cow::Borrowed(floats));
                    }
                }
                Ok(Cow::Owned(
                    bytes
                        .chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                        .collect(),
                ))
            }
            StorePrecision::F16 => self.read_vec(scan, viewpoint).map(Cow::Owned),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(seed: f32, dim: usize) -> Vec<f32> {
        (0..panorama_len(dim))
            .map(|i| seed + i as f32 * 0.25)
            .collect()
    }

    #[test]
    fn round_trip_f32_and_f16() {
        let dir = tempfile::tempdir().unwrap();
        for precision in [StorePrecision::F32, StorePrecision::F16] {
            let path = dir.path().join(format!("{precision:?}.bin"));
            let mut w = FeatureStoreWriter::create(&path, 3, precision).unwrap();
            w.add("s1", "a", &row(1.0, 3)).unwrap();
            w.add("s1", "b", &row(-2.0, 3)).unwrap();
            w.add("s2", "a", &row(5.5, 3)).unwrap();
            w.finish().unwrap();

            let store = FeatureStore::open(&path).unwrap();
            assert_eq!(store.len(), 3);
            assert_eq!(store.dim(), 3);
            assert_eq!(store.precision(), precision);
            // values are multiples of 0.25 below 32: exact in f16 too
            assert_eq!(
                &*store.view_features("s1", "b").unwrap(),
                row(-2.0, 3).as_slice()
            );
            assert_eq!(
                &*store.view_features("s2", "a").unwrap(),
                row(5.5, 3).as_slice()
            );
            let size = std::fs::metadata(&path).unwrap().len();
            let rows = 3 * 36 * 3 * precision.bytes() as u64;
            assert_eq!(size, 64 + rows + 3 * (2 + 2 + 2 + 1));
        }
    }

    #[test]
    fn every_widening_path_gives_halfs_value_for_every_f16() {
        let bytes: Vec<u8> = (0..=u16::MAX).flat_map(|h| h.to_le_bytes()).collect();
        let n = 1 << 16;
        let expected: Vec<f32> = (0..=u16::MAX).map(|h| f16::from_bits(h).to_f32()).collect();
        let same = |got: &[f32], path: &str| {
            for (i, (g, e)) in got.iter().zip(&expected).enumerate() {
                assert!(
                    g.to_bits() == e.to_bits() || (g.is_nan() && e.is_nan()),
                    "{path}: f16 {i:#06x} gave {g}, expected {e}"
                );
            }
        };
        let mut out = vec![0f32; n];
        widen_f16(&bytes, &mut out);
        same(&out, "dispatched");
        // An odd length leaves a scalar tail on every path.
        let odd = n - 5;
        let mut out = vec![0f32; odd];
        unsafe { widen_scalar(&bytes, out.as_mut_ptr(), 0, odd) };
        same(&out, "scalar");
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                let mut out = vec![0f32; odd];
                unsafe { widen_avx512(&bytes, out.as_mut_ptr(), odd) };
                same(&out, "avx512");
            }
            if std::arch::is_x86_feature_detected!("f16c") {
                let mut out = vec![0f32; odd];
                unsafe { widen_f16c(&bytes, out.as_mut_ptr(), odd) };
                same(&out, "f16c");
            }
        }
    }

    #[test]
    fn row_views_are_the_panoramas_slices_in_the_order_asked() {
        let dir = tempfile::tempdir().unwrap();
        for precision in [StorePrecision::F32, StorePrecision::F16] {
            let path = dir.path().join(format!("views-{precision:?}.bin"));
            let dim = 5;
            let mut w = FeatureStoreWriter::create(&path, dim, precision).unwrap();
            // multiples of 0.25 below 2048: exact in f16
            let panorama: Vec<f32> = (0..panorama_len(dim)).map(|i| i as f32 * 0.25).collect();
            w.add("s", "a", &row(3.0, dim)).unwrap();
            w.add("s", "b", &panorama).unwrap();
            w.finish().unwrap();
            let store = FeatureStore::open(&path).unwrap();
            let views = [35, 0, 7, 7, 18];
            let got = store.read_row_views(1, &views);
            let want: Vec<f32> = views
                .iter()
                .flat_map(|&v| panorama[v * dim..(v + 1) * dim].iter().copied())
                .collect();
            assert_eq!(got, want, "{precision:?}");
            assert!(store.read_row_views(0, &[]).is_empty());
        }
    }

    #[test]
    fn f16_rounds_to_nearest_half() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.bin");
        let mut w = FeatureStoreWriter::create(&path, 1, StorePrecision::F16).unwrap();
        let mut v = vec![0.0f32; 36];
        v[0] = 0.1;
        v[1] = 1000.3;
        w.add("s", "v", &v).unwrap();
        w.finish().unwrap();
        let store = FeatureStore::open(&path).unwrap();
        let got = store.view_features("s", "v").unwrap().into_owned();
        let mut into = vec![1f32; 36];
        store.read_into("s", "v", &mut into).unwrap();
        assert_eq!(into, got);
        assert_eq!(store.read_vec("s", "v").unwrap(), got);
        assert_eq!(store.row_index("s", "v"), Some(0));
        assert_eq!(store.row_index("s", "w"), None);
        assert_eq!(store.read_row_vec(0), got);
        assert!(store.read_into("s", "v", &mut [0f32; 35]).is_err());
        // nearest f16 to 0.1 is 0.0999755859375; spacing at 1000 is 0.5 -> 1000.5
        assert_eq!(got[0], 0.099_975_586);
        assert_eq!(got[1], 1000.5);
    }

    #[test]
    fn errors_name_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("e.bin");
        let mut w = FeatureStoreWriter::create(&path, 2, StorePrecision::F32).unwrap();
        let e = w.add("s", "short", &[0.0; 71]).unwrap_err().to_string();
        assert!(
            e.contains("'short'") && e.contains("expected 72") && e.contains("got 71"),
            "{e}"
        );
        w.add("s", "v", &[0.0; 72]).unwrap();
        let e = w.add("s", "v", &[0.0; 72]).unwrap_err().to_string();
        assert!(e.contains("twice"), "{e}");
        w.finish().unwrap();
        let store = FeatureStore::open(&path).unwrap();
        let e = store.view_features("s", "missing").unwrap_err().to_string();
        assert!(e.contains("'missing'") && e.contains("'s'"), "{e}");

        // an unfinished store and a truncated one do not open
        let unfinished = dir.path().join("u.bin");
        let mut w = FeatureStoreWriter::create(&unfinished, 2, StorePrecision::F32).unwrap();
        w.add("s", "v", &[0.0; 72]).unwrap();
        drop(w);
        let e = FeatureStore::open(&unfinished).unwrap_err().to_string();
        assert!(e.contains("not a feature store"), "{e}");
        let bytes = std::fs::read(&path).unwrap();
        let cut = dir.path().join("cut.bin");
        std::fs::write(&cut, &bytes[..bytes.len() - 3]).unwrap();
        let e = FeatureStore::open(&cut).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
    }
}
