//! Where the bundled data lives, and reading files that may be gzipped.

use std::io::Read;
use std::path::{Path, PathBuf};

use flate2::read::GzDecoder;

use crate::error::{EnvError, Result};

/// The environment variable that overrides [`repo_data_dir`].
pub const DATA_DIR_ENV: &str = "VLN_DATA_DIR";

/// The data directory: `$VLN_DATA_DIR` if set, else the repository's `data/` folder.
pub fn repo_data_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os(DATA_DIR_ENV) {
        if !dir.is_empty() {
            return PathBuf::from(dir);
        }
    }
    // crates/vln-env -> repository root
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .and_then(Path::parent)
        .map(|root| root.join("data"))
        .unwrap_or_else(|| PathBuf::from("data"))
}

/// The bundled Matterport3D connectivity graphs: `<data>/r2r/connectivity`.
pub fn bundled_connectivity_dir() -> PathBuf {
    repo_data_dir().join("r2r").join("connectivity")
}

/// The bundled R2R data folder: `<data>/r2r`.
pub fn bundled_r2r_dir() -> PathBuf {
    repo_data_dir().join("r2r")
}

/// `path` if it exists, else `path.gz` if that exists, else `path` (so the error names it).
pub fn resolve_maybe_gz(path: &Path) -> PathBuf {
    if path.exists() {
        return path.to_path_buf();
    }
    let mut gz = path.as_os_str().to_owned();
    gz.push(".gz");
    let gz = PathBuf::from(gz);
    if gz.exists() {
        gz
    } else {
        path.to_path_buf()
    }
}

/// Reads a UTF-8 text file, gunzipping it if its name ends in `.gz`.
///
/// If `path` does not exist but `path.gz` does, that is read instead.
pub fn read_maybe_gz(path: &Path) -> Result<String> {
    let path = resolve_maybe_gz(path);
    let bytes = std::fs::read(&path).map_err(|e| EnvError::io(&path, e))?;
    if path.extension().is_some_and(|e| e == "gz") {
        let mut text = String::with_capacity(bytes.len() * 8);
        GzDecoder::new(bytes.as_slice())
            .read_to_string(&mut text)
            .map_err(|e| EnvError::io(&path, e))?;
        Ok(text)
    } else {
        String::from_utf8(bytes).map_err(|e| {
            EnvError::io(
                &path,
                std::io::Error::new(std::io::ErrorKind::InvalidData, e),
            )
        })
    }
}

/// Opens a file for buffered streaming reads, gunzipping `*.gz` on the fly
/// (with the same `path.gz` fallback as [`read_maybe_gz`]).
pub fn open_maybe_gz(path: &Path) -> Result<Box<dyn std::io::BufRead + Send>> {
    let path = resolve_maybe_gz(path);
    let file = std::fs::File::open(&path).map_err(|e| EnvError::io(&path, e))?;
    if path.extension().is_some_and(|e| e == "gz") {
        Ok(Box::new(std::io::BufReader::new(GzDecoder::new(file))))
    } else {
        Ok(Box::new(std::io::BufReader::new(file)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    #[test]
    fn reads_plain_gz_and_falls_back_to_gz() {
        let dir = tempfile::tempdir().unwrap();
        let plain = dir.path().join("a.txt");
        std::fs::write(&plain, "hello").unwrap();
        assert_eq!(read_maybe_gz(&plain).unwrap(), "hello");

        let gz = dir.path().join("b.txt.gz");
        let mut enc =
            flate2::write::GzEncoder::new(std::fs::File::create(&gz).unwrap(), Default::default());
        enc.write_all(b"zipped").unwrap();
        enc.finish().unwrap();
        assert_eq!(read_maybe_gz(&gz).unwrap(), "zipped");
        assert_eq!(read_maybe_gz(&dir.path().join("b.txt")).unwrap(), "zipped");

        let err = read_maybe_gz(&dir.path().join("missing.txt")).unwrap_err();
        assert!(err.to_string().contains("missing.txt"), "{err}");
    }

    #[test]
    fn bundled_data_is_found() {
        assert!(resolve_maybe_gz(&bundled_r2r_dir().join("R2R_val_seen.json")).exists());
        assert!(bundled_connectivity_dir().is_dir());
    }
}
